#!/usr/bin/env bash
# Installs three.js for the web studio (and, as a dev dependency, the Khronos glTF validator
# the end-to-end tests run): `npm ci --prefix server/web` (from the npm registry,
# the version pinned in server/web/package-lock.json), unless node_modules already holds
# what that lockfile names. The pmg binary embeds it at compile time (server/src/api/studio.rs),
# so cargo needs it first: server/build.rs stops with this command when it is missing. Skipping
# a reinstall keeps the files' times, and so cargo does not rebuild the server for nothing.
set -euo pipefail
web="$(cd "$(dirname "${BASH_SOURCE[0]}")/../server/web" && pwd)"
installed="$web/node_modules/.package-lock.json"
if [ ! -f "$web/node_modules/three/package.json" ] || [ ! -f "$installed" ] \
  || [ "$web/package-lock.json" -nt "$installed" ]; then
  npm ci --prefix "$web" --no-audit --no-fund
fi
