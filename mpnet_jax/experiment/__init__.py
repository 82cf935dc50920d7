"""The experiment layer: config to objects, task arrays, variants, the workdir layout, preflight.

The one place that knows folders, stage names, logs and Orbax steps
(`layout`). Import the modules themselves (`from mpnet_jax.experiment import layout`).
"""
