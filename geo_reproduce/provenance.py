"""Where a run's data came from, as data (reproduce.json's `provenance`), and the one wording of it.

A record is {"kind", "dataset", "cap", "sac_stop"}; `kind` is one of KINDS. Every output words it
through `describe` (in full) or `short` (a table cell), so a local regeneration is never passed off
as D4RL's file.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

KINDS = ("d4rl", "regeneration", "capped-regeneration", "sepsis", "other")
_NOT_D4RL = "by geo-data generate (SAC replay buffer), not D4RL's dataset"
# The short phrase of each kind, as table cells and figure titles show it.
_SHORT = {"capped-regeneration": "not D4RL: capped local regeneration", "regeneration": "not D4RL: local regeneration",
          "d4rl": "D4RL's dataset file", "sepsis": "ICU-Sepsis MDP"}


def record(kind: str, dataset: str, cap: int | None = None, sac_stop: dict[str, Any] | None = None) -> dict[str, Any]:
    assert kind in KINDS, kind
    return {"kind": kind, "dataset": dataset, "cap": cap, "sac_stop": sac_stop}


def describe(prov: dict[str, Any]) -> str:
    """Provenance in words, e.g. 'hopper-medium-replay-gen: local regeneration; SAC stopped at ... not D4RL's dataset'."""
    kind, name = prov["kind"], prov["dataset"]
    if kind == "d4rl":
        return f"{name}: D4RL's dataset file"
    if kind == "sepsis":
        return f"{name}: patients sampled from the ICU-Sepsis MDP (estimated from MIMIC-III), not the paper's MIMIC-III cohort"
    if kind == "capped-regeneration":
        return f"{name}: capped local regeneration ({prov['cap']:,} env steps){_stop_words(prov, capped=True)} {_NOT_D4RL}"
    if kind == "regeneration":
        return f"{name}: local regeneration{_stop_words(prov)} {_NOT_D4RL}"
    return name


def short(prov: dict[str, Any], name: str) -> str:
    """`name` with its kind in brackets: 'hopper-medium-replay-gen (not D4RL: local regeneration)'."""
    return f"{name} ({kind})" if (kind := kind_words(prov)) else name


def kind_words(prov: dict[str, Any]) -> str:
    """The kind alone, as `short` brackets it ('not D4RL: local regeneration'); "" for data of no known kind."""
    return _SHORT.get(prov["kind"], "")


def from_words(words: str, dataset: str) -> dict[str, Any]:
    """The record of a run stamped before records existed: its kind recovered from the words `describe` wrote then."""
    kinds = (("capped local regeneration", "capped-regeneration"), ("local regeneration", "regeneration"),
             ("D4RL's dataset file", "d4rl"), ("ICU-Sepsis MDP", "sepsis"))
    return record(next((kind for phrase, kind in kinds if phrase in words), "other"), dataset)


def _stop_words(prov: dict[str, Any], capped: bool = False) -> str:
    """Where SAC stopped; a full regeneration cut short by --max-steps said so (a capped one is cut short by design)."""
    stop = prov.get("sac_stop")
    if not stop:
        return ""
    if not capped and stop.get("complete", True) is False:  # never the rule's dataset under its name
        rule = "D4RL's size" if stop["target"] == float("inf") else f"medium's score {stop['target']:.1f}"
        return (f"; SAC recorded for {stop.get('steps', 0):,} env steps, cut short by --max-steps before {rule} "
                f"(UNFINISHED), score {stop['score']:.1f}")
    if stop["target"] == float("inf"):  # geo-data generate --rule d4rl-size
        return f"; SAC recorded for {stop.get('steps', 0):,} env steps (D4RL's size), final score {stop['score']:.1f}"
    return (f"; SAC stopped at score {stop['score']:.1f} (medium: {stop['target']:.1f}, "
            f"{'reached' if stop['reached'] else 'not reached'})")


def sac_stop(path: Path | None) -> dict[str, Any] | None:
    """Where geo-data generate stopped SAC, from a generated file's metadata: {score, target, reached}, or None."""
    if path is None:
        return None
    import h5py

    with h5py.File(path, "r") as f:
        meta = f.get("metadata")
        if meta is None or "stop_score" not in meta:
            return None
        stop = {"score": float(meta["stop_score"][()]), "target": float(meta["target_score"][()]),
                "reached": bool(meta["reached_target"][()]), "steps": int(meta["steps"][()])}
        if "complete" in meta and not bool(meta["complete"][()]):  # recorded only where false: older records stay as they were
            stop["complete"] = False
        return stop
