"""geo-pessimism's task files: per-task hyperparameters (`<task>.toml`, `default.toml`) and the
paper's published numbers (`paper_results.toml`).

A package only so that a wheel ships the TOML files as package data; nothing here is code.
`trainer.task_files.configs_dir()` says which copy is read ($GEO_CONFIGS_DIR, ./configs, this one).
"""

# Marks this `configs` package as geo-pessimism's (the name is generic): trainer/task_files.py checks it.
GEO_PESSIMISM_TASK_FILES = True
