"""The stages: stateful loops over the pure steps, with progress, checkpoints and metric files.

`train` (pre-training), `meta_train`, `evaluate`, `benchmark_planners` and
`pipeline` (`--mode=all`). Import the modules themselves
(`from mpnet_jax.stages import train`).
"""
