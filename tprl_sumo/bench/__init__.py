"""The benchmarks behind every speed figure in docs/performance.md, one module per `tprl bench` command.

- `sim`: bare SUMO steps/s (the ceiling) and the World's own cost per step.
- `env`: the full stack (rule policy + hybrid A* + MPC + emergency brake + SUMO), as the World drives it and
  through `TPRLParallelEnv`, against bare SUMO in the same run.
- `planner`: hybrid A* on seeded lane-change situations, judged by `tprl_sumo.planning.oracle`.
- `mpc`: MPC solve time and tracking error in closed loop.
- `rules`: labels + LTL monitors (`bench_monitors`, `bench_rules`).
- `train`: one PPO epoch of the oval TPRL setup, collection vs update.
- `scale`: collection throughput with 1..K rollout workers, local or on Ray, and the scaling efficiency.
- `export`: one decision of a policy exported to ONNX / TorchScript (`tprl export`) against the torch policy.

Nothing is imported here: `import tprl_sumo.bench.mpc` loads neither SUMO nor torch.
"""
