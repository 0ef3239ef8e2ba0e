"""`make reproduce` (`python -m geo_reproduce --profile quick|paper|cpu|smoke`): every experiment of the paper,
from data to report, resumable.

The plan, in order:
  1. data       D4RL's medium-replay files when present; else the store's full local regenerations
                (`<task>-medium-replay-gen`); else generate one: in full (paper) or capped (quick),
                stamped as such everywhere. icu-sepsis-v2 is sampled from the ICU-Sepsis MDP.
  2. penalties  geo-build k = 10, α = 0.3 per dataset (skipped when a table for the same data exists).
  3. training   BC, CQL, IQL, Geo-IQL per dataset, the seeds batched in one run each, under
                artifacts/reproduce/<hash>/ where the hash covers the run's full configuration:
                finished runs are skipped, interrupted ones resumed from their last checkpoint.
  4. report     artifacts/report/ (geo_reproduce/report/).

Modules: plan (profiles, data and training jobs), provenance (where data came from, in words),
identity (a run's hash), estimates (speeds and times), stages, execution, results (report, publish), cli.
"""
