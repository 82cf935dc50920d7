"""ml_collections experiment configs, one file per environment family.

Each file's `get_config(variant)` takes the string after ':' in
`--config=experiments/configs/<name>.py:<variant>`.
"""
