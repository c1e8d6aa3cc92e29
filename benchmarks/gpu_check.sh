#!/usr/bin/env bash
# One-shot GPU check: on a CUDA machine, run the gpu-marked tests, then the PTv3 / policy
# / serving / VLM benchmarks on CUDA; write gpu_check.json and gpu_check.md under OUT_DIR.
# Budget: one 10-minute command (the step timeouts add up to 600 s; a failed step is recorded, the
# others still run; the exit status is non-zero if any step failed).
#
#   benchmarks/gpu_check.sh                 # OUT_DIR defaults to $OUT, else benchmarks/results/gpu_check
#   PYTHON=.venv/bin/python OUT_DIR=/tmp/gpu benchmarks/gpu_check.sh
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PYTHON="${PYTHON:-}"
if [[ -z "$PYTHON" ]]; then
  if [[ -x .venv/bin/python ]]; then PYTHON=.venv/bin/python; else PYTHON=python3; fi
fi
OUT_DIR="${OUT_DIR:-${OUT:-benchmarks/results/gpu_check}}"
mkdir -p "$OUT_DIR"
export PYTHONPATH="$ROOT/src${PYTHONPATH:+:$PYTHONPATH}"
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 TOKENIZERS_PARALLELISM=false

if ! "$PYTHON" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
  echo "gpu_check: no CUDA device visible to $PYTHON (torch.cuda.is_available() is False)" >&2
  exit 2
fi

declare -A STATUS SECONDS_TAKEN
FAILED=0
step() {  # step NAME TIMEOUT_S COMMAND...
  local name="$1" limit="$2"
  shift 2
  local t0=$SECONDS rc=0
  echo "== $name (timeout ${limit}s): $*"
  timeout --kill-after=10 "$limit" "$@" > "$OUT_DIR/$name.log" 2>&1 || rc=$?
  SECONDS_TAKEN[$name]=$((SECONDS - t0))
  if [[ $rc -eq 0 ]]; then STATUS[$name]=ok; elif [[ $rc -eq 124 || $rc -eq 137 ]]; then STATUS[$name]=timeout; else STATUS[$name]="failed ($rc)"; fi
  [[ $rc -eq 0 ]] || FAILED=1
  echo "   ${STATUS[$name]} in ${SECONDS_TAKEN[$name]}s (log: $OUT_DIR/$name.log)"
  tail -n 3 "$OUT_DIR/$name.log" || true
}

"$PYTHON" -c "import torch; print('device:', torch.cuda.get_device_name(0), '| torch', torch.__version__)" \
  | tee "$OUT_DIR/device.txt"

# 1. gpu-marked tests: PTv3 reference fixture on CUDA, batch invariance, deterministic sparse-conv
#    backward (tests/ptv3/test_gpu.py), the VLM on CUDA (tests/vlm/test_real_and_gpu.py)
step tests 150 "$PYTHON" -m pytest -m "gpu and not slow" tests -q -rs -p no:cacheprovider \
  --junitxml="$OUT_DIR/gpu_tests.xml"
# 2. PTv3 Concerto-large and PointACT-S/L on CUDA (JSON + markdown)
step bench 150 "$PYTHON" benchmarks/gpu_bench.py --out-dir "$OUT_DIR" --repeats 10 --warmup 3
# 3. serving on CUDA (tiny and S configs, the tiny random VLM)
step serve 75 "$PYTHON" benchmarks/serve.py --device cuda --configs tiny,S --requests 10 --requests-big 3 \
  --out "$OUT_DIR/serve.json"
# 4. the tiny VLM backbone on CUDA
step vlm 45 "$PYTHON" benchmarks/vlm_backbone.py --device cuda
# 5. the paper's scale: a random-weight Qwen2.5-VL-3B (all 36 LLM layers, 32 ViT blocks) + PointACT-L at
#    4096 points, bf16 autocast: the training step, inference Hz with the VLM encoded every call and with
#    its tokens reused, peak GPU memory per step, the GPU plan for batch 128 on 2 GPUs
step paper_scale 180 "$PYTHON" benchmarks/paper_scale.py --device cuda --autocast bf16 --repeats 10 \
  --skip-serve --threads 8 --out "$OUT_DIR/paper_scale"

{
  echo "# GPU check ($(date -u +%Y-%m-%dT%H:%MZ), $(cat "$OUT_DIR/device.txt"))"
  echo
  echo "| step | status | seconds |"
  echo "| --- | --- | ---: |"
  for name in tests bench serve vlm paper_scale; do echo "| $name | ${STATUS[$name]} | ${SECONDS_TAKEN[$name]} |"; done
  echo
  if [[ -f "$OUT_DIR/gpu_bench.md" ]]; then cat "$OUT_DIR/gpu_bench.md"; fi
  if [[ -f "$OUT_DIR/paper_scale/paper_scale.json" ]]; then
    echo
    "$PYTHON" benchmarks/paper_scale.py --markdown "$OUT_DIR/paper_scale/paper_scale.json"
  fi
} > "$OUT_DIR/gpu_check.md"

"$PYTHON" - "$OUT_DIR" <<'PY'
import json, pathlib, sys
out = pathlib.Path(sys.argv[1])
result = {"device": (out / "device.txt").read_text().strip(), "steps": {}}
for line in (out / "gpu_check.md").read_text().splitlines():
    cells = [c.strip() for c in line.strip("|").split("|")]
    if len(cells) == 3 and cells[0] in ("tests", "bench", "serve", "vlm", "paper_scale"):
        result["steps"][cells[0]] = {"status": cells[1], "seconds": int(cells[2])}
for name in ("gpu_bench.json", "serve.json", "paper_scale/paper_scale.json"):
    path = out / name
    if path.is_file():
        result[path.stem] = json.loads(path.read_text())
(out / "gpu_check.json").write_text(json.dumps(result, indent=1))
PY
cat "$OUT_DIR/gpu_check.md"
echo "wrote $OUT_DIR/gpu_check.json and $OUT_DIR/gpu_check.md"
exit "$FAILED"
