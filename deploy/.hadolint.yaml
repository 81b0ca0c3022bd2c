# hadolint configuration, used by deploy/check.sh (hadolint --config deploy/.hadolint.yaml).
# Passing it explicitly keeps a user's ~/.config/hadolint.yaml out of the result.
# Fail on every finding, style level included (hadolint's default stops at info).
failure-threshold: style
# No rule is ignored here: the Dockerfile ignores DL3008 and DL3025 inline, each
# with its reason on the line above.
ignored: []
