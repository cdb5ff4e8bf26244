#!/usr/bin/env bash
# README command 1: set up, then run the paper's Table 1 study and a short sim loop; results under results/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/gpmpc paper --seeds 9 --out results/paper
.venv/bin/gpmpc loop --scenario experiment --duration 30 --record results/loop/loop.mcap --out results/loop
