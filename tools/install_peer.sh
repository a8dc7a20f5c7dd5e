#!/usr/bin/env bash
# Build the peer venv for benchmarks/lerobot_smolvla.py: LeRobot 0.4.4 (SmolVLAPolicy) beside the
# system python's torch 2.13 CPU build.
#
#   bash tools/install_peer.sh            # -> .venv-peer (VENV=... for another place)
#   .venv-peer/bin/python benchmarks/lerobot_smolvla.py --data data/pb64 --out outputs/peer/pb
#
# - --system-site-packages: the venv sees the system torch 2.13.0+cpu (and the rest of
#   fdvla-gym's requirements); what .[peer] pins lower (transformers<5, huggingface-hub<0.36,
#   diffusers<0.36) goes into the venv and shadows the system's copies there only.
# - lerobot==0.4.4 pins torch<2.11 and torchvision<0.26, and pulls hardware and logging packages
#   the dataset + SmolVLA path never imports: it goes in with --no-deps, and so does
#   torchvision==0.28.0 (the release paired with torch 2.13). PyPI's torchvision wheel is a CUDA
#   build whose C extension cannot load beside the CPU torch; the benchmark's import_torchvision()
#   works around that (the pure-Python transforms LeRobot uses are unaffected).
# - then fdvla-gym itself, editable, with the [peer] extra of setup.cfg (LeRobot's other
#   requirements on that path, at lerobot 0.4.4's own pins).
#
# Known good (2 CPU cores, python 3.11): transformers 4.57.6, tokenizers 0.22.2, datasets 4.8.5,
# huggingface-hub 0.35.3, diffusers 0.35.2, draccus 0.10.0, einops 0.8.2, jsonlines 4.0.0,
# deepdiff 8.6.2, termcolor 3.4.0, num2words 0.5.14, av 15.1.0, pyserial 3.5.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python}
VENV=${VENV:-.venv-peer}

"$PYTHON" -c 'import torch; print("system torch", torch.__version__)'
"$PYTHON" -m venv --system-site-packages "$VENV"
pip=("$VENV/bin/python" -m pip --disable-pip-version-check)
"${pip[@]}" install --no-deps "lerobot==0.4.4" "torchvision==0.28.0"
"${pip[@]}" install -e ".[peer]"
"$VENV/bin/python" benchmarks/lerobot_smolvla.py --check
