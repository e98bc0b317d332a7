#!/usr/bin/env bash
# The torchrun launch shared by dist_train.sh and dist_test.sh:
#   tools/dist_launch.sh NUM_PROCS SCRIPT [SCRIPT args...]
# runs tools/SCRIPT with its arguments unchanged (the callers add `--launcher pytorch`)
# under `python -m torch.distributed.run`, the repository root on PYTHONPATH.
# From the environment: NNODES (default 1), NODE_RANK (0), MASTER_ADDR (127.0.0.1),
# PORT (29500; one per concurrent job), PYTHON (interpreter, default python).
GPUS=$1
SCRIPT=$2
NNODES=${NNODES:-1}
NODE_RANK=${NODE_RANK:-0}
PORT=${PORT:-29500}
MASTER_ADDR=${MASTER_ADDR:-"127.0.0.1"}
PYTHON=${PYTHON:-python}
PYTHONPATH="$(dirname "$0")/..":${PYTHONPATH:-} \
$PYTHON -m torch.distributed.run \
    --nnodes=$NNODES --node_rank=$NODE_RANK --master_addr=$MASTER_ADDR \
    --nproc_per_node=$GPUS --master_port=$PORT \
    "$(dirname "$0")/$SCRIPT" "${@:3}"
