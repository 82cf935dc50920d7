"""The viz layer: figures (each a function returning a `Figure`), plots and report tables.

No pyplot state is kept; importing this package imports neither matplotlib nor
the modules. Import them as `from mpnet_jax.viz import figures`.
"""
