#!/usr/bin/env bash
# GPU figures in one call, on a machine with an NVIDIA GPU and JAX's CUDA wheels installed:
#
#     bash experiments/gpu_check.sh [OUT_DIR]          # default OUT_DIR: $OUT, else gpu-check
#
# with $PYTHON (default: python) the interpreter that has JAX.
# Writes OUT_DIR/devices.txt (what JAX sees), OUT_DIR/bench.json and bench.log
# (experiments.bench: training on the GPU, the CPU predictor beside it, the PyTorch
# reference on this interpreter's torch when it has one) and OUT_DIR/run/ with run.log (a
# short embedded default run, 300 steps). Nothing is downloaded: the machine's own jax, flax,
# optax, orbax-checkpoint and pandas are used, and jraph (pure Python) comes from
# WHEELS=DIR when the machine lacks it (`pip download --no-deps jraph -d DIR` beforehand).
# Each part has its own time limit, so that one that hangs leaves the others' files.
set -uo pipefail
cd "$(dirname "$0")/.."
out=${1:-${OUT:-gpu-check}}
py=${PYTHON:-python}
mkdir -p "$out"
if ! "$py" -c "import jraph" 2>/dev/null && [ -n "${WHEELS:-}" ]; then
  "$py" -m pip install --quiet --no-index --find-links "$WHEELS" jraph
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
"$py" - > "$out/devices.txt" 2>&1 <<'EOF'
import jax
print("jax", jax.__version__, "backend", jax.default_backend())
print(jax.devices())
EOF
cat "$out/devices.txt"
torch=()
"$py" -c "import torch" 2>/dev/null && torch=(--torch-python "$(command -v "$py")")
timeout 300 "$py" -m experiments.bench --prepare-files 0 --devices 1 --json "$out/bench.json" "${torch[@]}" \
  > "$out/bench.log" 2>&1
echo "bench: exit $? (the last lines of $out/bench.log:)"; tail -n 12 "$out/bench.log"
timeout 240 "$py" -m experiments.train_ngsim --max-steps 300 --no-progress --workdir "$out/run" \
  > "$out/run.log" 2>&1
echo "run: exit $?"; tail -n 4 "$out/run.log"
