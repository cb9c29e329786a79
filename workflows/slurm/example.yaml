# Example Slurm profile for a typical GPU cluster: `pipeline submit cohort.yaml --profile
# workflows/slurm/example.yaml`. Every field is optional; see pipeline/src/exec/slurm/README.md.
partition: batch              # default partition of every job
account: cardio-tavr          # --account
# qos: normal
modules: [gcc/12.2]           # `module load …` before the worker, in every script
setup:                        # raw shell lines after the modules
  - export OMP_NUM_THREADS=${SLURM_CPUS_PER_TASK:-1}
# pipeline: /shared/apps/tavr/bin/pipeline   # binary seen from the nodes (default: this one)
max_array_size: 1001          # the cluster's MaxArraySize (`scontrol show config`)
throttle: 40                  # ≤ 40 running tasks per array (--array=…%40)
requeue: false                # true: let Slurm requeue on node failure (tasks are idempotent)
groups:
  gpu:                        # crop, heart (and load): GPU inference
    partition: gpu
    gpus: 1                   # --gres=gpu:1 (0 omits --gres)
    # gpu_type: a100          # --gres=gpu:a100:1
    cpus: 4
    mem: 16G
    time: "01:00:00"
  cpu:                        # calcification, assemble, qc, deck, fea_check, export
    cpus: 8
    mem: 32G
    time: "04:00:00"
    # extra: ["--constraint=skylake"]
report: { cpus: 1, mem: 2G, time: "00:15:00" }
abaqus:                       # `pipeline submit --with-abaqus`
  module: abaqus/2023
  command: abaqus
  licenses: abaqus@flexlm     # Slurm licence; count floor(5 * cpus^0.422): --licenses=abaqus@flexlm:12
  cpus: 8                     # Abaqus cpus= (and --cpus-per-task)
  # scratch: /local/scratch   # base of Abaqus scratch= (default $TMPDIR, else /tmp)
  mem: 64G
  time: "24:00:00"
