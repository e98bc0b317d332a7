#!/usr/bin/env bash
# Distributed testing with torchrun and mmengine's `pytorch` launcher.
#   tools/dist_test.sh CONFIG CHECKPOINT NUM_PROCS [test.py args...]
# Multi-node: NNODES=2 NODE_RANK=0|1 MASTER_ADDR=host PORT=29500 tools/dist_test.sh CONFIG CHECKPOINT 8 ...
# PYTHON (interpreter, default python) and PORT (default 29500; one per concurrent
# job) come from the environment.  Slurm and details: docs/reliability.md.
# CPU machines use the gloo backend automatically (mmengine picks it without CUDA).
# The torchrun command itself: dist_launch.sh.
CONFIG=$1
CHECKPOINT=$2
GPUS=$3
exec bash "$(dirname "$0")/dist_launch.sh" "$GPUS" test.py "$CONFIG" "$CHECKPOINT" \
    --launcher pytorch "${@:4}"
