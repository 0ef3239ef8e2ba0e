"""The kernel every package shares: user errors and console scripts, atomic writes, file digests, torch/CPU
thread control, headless figures, installed versions, lazy package attributes. It imports none of them."""
