#!/usr/bin/env bash
# The checks that need an NVIDIA GPU, in one short run (about 5 minutes on one H100):
#   1. the test suite's device-parametrised tests on CUDA (renderer kernels against the
#      oracle, gradients, the pose objective and solver against the CPU kernels, loss
#      and bank updates, a short training run with float16 AMP and its resume);
#   2. renderer, pose-solver and training speed on CUDA (JSON into $OUT or ./cuda-check/).
# The pose figure answers the issue's question "the 10.8k-image PASCAL3D+ test set in
# under 10 minutes on one GPU": multiply seconds_per_image at the large batch by 10800
# and add 10800 / inference_images_per_s of train_cuda.json (one ResNet50 forward per
# image). pose_cuda_translation.json is infer's setting (the principal point solved too).
#
#   bash benchmarks/cuda_check.sh            # after `bash dev.sh test` has built .venv
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-cuda-check}
mkdir -p "$OUT"
"$PY" -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.cuda.get_device_name())"
# the full report is kept, and a failing test does not stop the benchmarks
"$PY" -m pytest -q -rfE -k "cuda" -p no:cacheprovider tests > "$OUT/pytest_cuda.txt" 2>&1 \
    || echo "some CUDA tests failed: see $OUT/pytest_cuda.txt" >&2
tail -5 "$OUT/pytest_cuda.txt"
"$PY" benchmarks/render.py --device cuda --backend torch --repeats 11 > "$OUT/render_cuda.json"
"$PY" benchmarks/pose.py --devices cuda --batches 1,32,256 > "$OUT/pose_cuda.json"
"$PY" benchmarks/pose.py --devices cuda --batches 32 --translation > "$OUT/pose_cuda_translation.json"
"$PY" benchmarks/train.py --device cuda --backbones resnet50 --batch-size 32 --crop 256x672 --amp > "$OUT/train_cuda.json"
echo "wrote $OUT/"
