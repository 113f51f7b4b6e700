# Deployments of every stage of the pipeline.
# On a cluster: `prefect work-pool create abc --type process`, `prefect deploy --all`, then `prefect worker start -p abc`
# on each machine that holds the workspace ($ABC_HOME).
name: abc-pipeline
prefect-version: 3.9.4

pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $ABC_PROJECT_DIR }}"

deployments:
  - name: default
    entrypoint: flows/prepare_data.py:prepare_data
    description: ingest → re-encode → index for the given paths
    parameters: {paths: [], format: auto, workers: 2, runner: threads}
    work_pool: {name: abc}
  - name: default
    entrypoint: flows/ingest.py:ingest
    description: record the episodes under a path in the catalog
    work_pool: {name: abc}
  - name: default
    entrypoint: flows/reencode.py:reencode
    description: write the training cache of every ingested episode
    work_pool: {name: abc}
  - name: default
    entrypoint: flows/index.py:index
    description: verify encoded episodes through the frame index and refresh norm stats
    work_pool: {name: abc}
  - name: default
    entrypoint: flows/pretrain.py:pretrain
    description: pretrain ABC-DiT on catalog episodes (SQL selection or mixture), the tiny recipe for an hour of CPU time; reruns resume
    parameters: {preset: tiny, train: {steps: 100000, cpu_budget_s: 3600}}
    work_pool: {name: abc}
  - name: vla
    entrypoint: flows/pretrain.py:pretrain
    description: pretrain ABC-VLA (Gemma 3 + the DiT head; vlm_weights, a local Hugging Face folder, or random vla-tiny)
    parameters: {preset: vla-tiny, conditioning: adaln, vlm_weights: null, train: {steps: 2000, batch_size: 32}}
    work_pool: {name: abc}
  - name: default
    entrypoint: flows/sim_eval.py:sim_eval
    description: score checkpoints × tasks × seeded trials in simulation (rubric breakdown, rollout videos)
    parameters: {tasks: ["bottles:bottles=1"], trials: 10, workers: 2}
    work_pool: {name: abc}
  - name: default
    entrypoint: flows/sim_eval.py:sim_eval_sweep
    description: every 15 minutes, sim-evaluate the kept checkpoints that have no sim results yet
    parameters: {tasks: ["bottles:bottles=1"], trials: 10, workers: 2}
    schedules:
      - interval: 900
    work_pool: {name: abc}
  - name: default
    entrypoint: flows/real_eval.py:real_eval_queue
    description: queue real-robot trials per checkpoint and task; interactive=true pauses for each rubric
    parameters: {checkpoints: [], tasks: ["bottles"], trials: 10}
    work_pool: {name: abc}
  - name: default
    entrypoint: flows/finetune.py:finetune
    description: finetune a catalog checkpoint on SQL-selected episodes (LR 1e-5); checkpoints record the parent
    parameters: {checkpoint: "", train: {steps: 1000}}
    work_pool: {name: abc}
  - name: default
    entrypoint: flows/dagger_round.py:dagger_round
    description: one DAgger round in sim (expert watching through a simulated passive leader), 80:10:10 training
    parameters: {task: "bottles:bottles=1", episodes: 4, train: {steps: 200}}
    work_pool: {name: abc}
