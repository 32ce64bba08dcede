# Experiment budget of the cpu profile (gnnreg experiment / make ablation-all), applied after
# configs/cpu.yaml and before each experiment's override: 200 training steps instead of 600, with
# the loss schedules compressed by the same factor 1/3 (same arctan shapes), so the decays of
# lambda_seg / lambda_edge still happen inside the run and the "Constant lambda" ablations still
# differ from "Ours". Measured on 2 shared cores: ~1.3 s per "Ours" step under load (0.7-1 s quiet),
# so a run (fit + evaluate) takes 3-5 minutes and the 18 ablation runs (9 rows x 2 seeds) about an
# hour. Touch only trainer/model keys: NiftyReg rows are evaluated on configs/cpu.yaml's data alone.
trainer:
  max_steps: 200
model:
  init_args:
    delay_schedule: {kind: delay, center: 20, scale: 1}      # cpu: 60, 1
    seg_schedule: {kind: decay, center: 133, scale: 13}      # cpu: 400, 40
    edge_schedule: {kind: decay, center: 133, scale: 13}     # cpu: 400, 40
