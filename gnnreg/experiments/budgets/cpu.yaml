# Experiment budget of the cpu profile (gnnreg experiment / make ablation-all), applied after
# configs/cpu.yaml and before each experiment's override: fewer training steps than the profile's,
# with the loss schedules compressed by the same factor (same arctan shapes), so the decays of
# lambda_seg / lambda_edge still happen inside the run and the "Constant lambda" ablations still
# differ from "Ours". Touch only trainer/model keys: NiftyReg rows are evaluated on configs/cpu.yaml's
# data alone.
trainer:
  max_steps: 200
model:
  init_args:
    loss:
      init_args:
        delay_schedule: {kind: delay, center: 20, scale: 1}
        seg_schedule: {kind: decay, center: 133, scale: 13}
        edge_schedule: {kind: decay, center: 133, scale: 13}
