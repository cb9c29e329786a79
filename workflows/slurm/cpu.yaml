# Slurm profile for a cluster without GPUs (or a build without the `wgpu` backend):
# `pipeline submit cohort.yaml --profile workflows/slurm/cpu.yaml`. The `gpu` group (load, crop,
# heart) asks for no GPU and runs the heart net on the CPU backend (`flex`, the cohort
# default), so it wants CPUs instead. Every field is optional; see
# pipeline/src/exec/slurm/README.md.
# partition: compute
# account: cardio-tavr
setup:
  - export OMP_NUM_THREADS=${SLURM_CPUS_PER_TASK:-1}
# pipeline: /shared/apps/tavr/bin/pipeline   # or a wrapper around the Apptainer image
#                                            # (workflows/apptainer/README.md)
max_array_size: 1001          # the cluster's MaxArraySize (`scontrol show config`)
throttle: 50                  # ≤ 50 running tasks per array
target_task_minutes: 20       # default --studies-per-task: about this long per task
# studies_per_task: 8         # or fix it (--studies-per-task overrides both)
groups:
  gpu:                        # load, crop, heart: flex on CPUs, no --gres
    gpus: 0
    cpus: 4
    mem: 8G
    time: "02:00:00"          # per task, i.e. for all its studies
  cpu:                        # calcification, assemble, qc, deck, fea_check, export
    cpus: 4
    mem: 32G                  # up to `cpus` studies at once; the fine bundle's CalculiX
                              # check peaks at ≈ 6 GB per study
    time: "04:00:00"
report: { cpus: 1, mem: 2G, time: "00:15:00" }
abaqus:                       # `pipeline submit --with-abaqus`
  # module: abaqus/2023
  # licenses: abaqus@flexlm   # Slurm licence name; the count is floor(5 * cpus^0.422)
  cpus: 8                     # 12 tokens
  mem: 32G
  time: "24:00:00"
