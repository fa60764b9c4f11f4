#!/bin/bash
# hwm workers as a Slurm job array: each array task joins a running `hwm run` as one worker
# with the task's CPUs (and GPUs), and leaves once the run has ended (idle for HWM_IDLE_S).
#
#   sbatch --array=1-8 scripts/slurm-workers.sbatch 10.0.0.5:7447 ~/.hwm-run-token
#
# The coordinator was started with --listen/--allow-remote and a password or TLS
# (docs/multi-machine.md); HWM_USER and HWM_ZENOH_PASSWORD pass through sbatch's environment.
#SBATCH --job-name=hwm-workers
#SBATCH --cpus-per-task=4
#SBATCH --time=24:00:00
#SBATCH --output=hwm-worker-%A_%a.log
set -euo pipefail
COORDINATOR=${1:?usage: sbatch --array=1-N scripts/slurm-workers.sbatch HOST:PORT TOKEN_FILE}
TOKEN_FILE=${2:?usage: sbatch --array=1-N scripts/slurm-workers.sbatch HOST:PORT TOKEN_FILE}
cd "${SLURM_SUBMIT_DIR:-.}"  # the same checkout as the coordinator's (its code digest is checked)
HWM=${HWM:-.venv/bin/hwm}
exec $HWM worker --connect "tcp/$COORDINATOR" --token-file "$TOKEN_FILE" \
    --slots "${SLURM_CPUS_PER_TASK:-1}" --gpus "${SLURM_GPUS_ON_NODE:-0}" \
    --exit-when-idle "${HWM_IDLE_S:-300}" ${HWM_USER:+--user "$HWM_USER"}
