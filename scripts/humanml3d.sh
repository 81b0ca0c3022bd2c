#!/usr/bin/env bash
# HumanML3D, ready (issue 12). With a folder in the official layout (new_joint_vecs/,
# new_joints/, texts/, train.txt, val.txt, test.txt), one command trains the paper-size
# model (configs/paper.toml: d 512, 4 + 4 layers; DDP over GPUS processes with torchrun) and
# one evaluates it with our protocol (docs/quality.md): export, train the text-motion
# evaluator on the folder, the ablation tables.
#
#   bash scripts/humanml3d.sh train DATA RUN [GPUS] [-- pmg-train args]
#   bash scripts/humanml3d.sh eval DATA RUN OUT [-- pmg-quality args]
#
# train: writes DATA/pmg_mean.npy and pmg_std.npy first when missing (PMG's 267-dim
# normalization over the train split); GPUS > 1 runs `torchrun --nproc_per_node GPUS`, 1 or
# absent one process (CUDA when there is one), 0 the CPU. The run keeps RUN/checkpoint.pt
# and a compact resume state RUN/state.pt; run the same command with `-- --resume` to go on.
# eval: OUT/bundle (pmg-export --int8), OUT/evaluator (pmg-train-evaluator, skipped when
# OUT/evaluator/checkpoint.pt exists; PMG_EVALUATOR_ARGS are added to it), then pmg-quality
# into OUT/quality.json, OUT/results.md and OUT/results-quality.png.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bin="${PMG_VENV:-$root/models/.venv}/bin"
usage() { sed -n '2,18p' "${BASH_SOURCE[0]}" >&2; exit 2; }
[ -x "$bin/python" ] || { echo "humanml3d.sh: $bin/python missing: run scripts/python-env.sh first" >&2; exit 2; }

cmd="${1:-}"; shift || true
pos=()
while [ $# -gt 0 ] && [ "$1" != "--" ]; do pos+=("$1"); shift; done
[ "${1:-}" = "--" ] && shift
extra=("$@")

check_data() {
  local d="$1"
  for p in new_joint_vecs texts train.txt test.txt; do
    [ -e "$d/$p" ] || { echo "humanml3d.sh: $d/$p missing: not a HumanML3D-layout folder" >&2; exit 2; }
  done
}

case "$cmd" in
  train)
    [ ${#pos[@]} -ge 2 ] || usage
    data="${pos[0]}"; run="${pos[1]}"; gpus="${pos[2]:-1}"
    check_data "$data"
    if [ ! -f "$data/pmg_mean.npy" ] || [ ! -f "$data/pmg_std.npy" ]; then
      echo "humanml3d.sh: computing $data/pmg_mean.npy, pmg_std.npy (train split)" >&2
      "$bin/python" -c "import sys; from pmg.data import compute_mean_std; compute_mean_std(sys.argv[1], 'train')" "$data"
    fi
    args=(--config "$root/models/configs/paper.toml" --data "$data" --out "$run" --state "$run/state.pt")
    if [ "$gpus" -gt 1 ]; then
      exec "$bin/torchrun" --standalone --nproc_per_node "$gpus" -m pmg.train "${args[@]}" "${extra[@]}"
    elif [ "$gpus" -eq 0 ]; then
      exec "$bin/pmg-train" "${args[@]}" --device cpu "${extra[@]}"
    else
      exec "$bin/pmg-train" "${args[@]}" "${extra[@]}"
    fi
    ;;
  eval)
    [ ${#pos[@]} -eq 3 ] || usage
    data="${pos[0]}"; run="${pos[1]}"; out="${pos[2]}"
    check_data "$data"
    [ -f "$run/checkpoint.pt" ] || { echo "humanml3d.sh: $run/checkpoint.pt missing: train first" >&2; exit 2; }
    mkdir -p "$out"
    "$bin/pmg-export" --checkpoint "$run/checkpoint.pt" --out "$out/bundle" --int8
    if [ ! -f "$out/evaluator/checkpoint.pt" ]; then
      # shellcheck disable=SC2086  # PMG_EVALUATOR_ARGS is a list of words
      "$bin/pmg-train-evaluator" --data "$data" --out "$out/evaluator" --quiet ${PMG_EVALUATOR_ARGS:-}
    fi
    exec "$bin/pmg-quality" --bundle "$out/bundle" --evaluator "$out/evaluator/checkpoint.pt" --data "$data" \
      --json "$out/quality.json" --results "$out/results.md" --figure "$out/results-quality.png" "${extra[@]}"
    ;;
  *) usage ;;
esac
