"""D4RL gym-mujoco v2 datasets: names, lookup, download, and the HDF5 loader.

Files keep D4RL's own names (`hopper_medium_replay-v2.hdf5`) and are looked up, in order, in
`$D4RL_DATASET_DIR`, `~/.d4rl/datasets/` and the local store `datasets/`; a missing file is
downloaded from D4RL's published address into `$D4RL_DATASET_DIR` if set, else `datasets/`.

Layout read (D4RL's): observations [N, ds], actions [N, da], rewards [N], terminals [N],
timeouts [N] (optional), next_observations [N, ds] (optional), infos/* and metadata/* (optional).

Timeouts: `terminals` are true terminations (no bootstrap); `timeouts` are time-limit cut-offs
(the episode ends but the state is not terminal: bootstrap). So episode_ends = terminals | timeouts
and Transitions.terminals = terminals only. The stored next_observations are used when present
(v2 files have them). Without them, s'_i = s_{i+1}; a time-limit row (and a non-terminal last row)
has no successor in the file, so, as D4RL's own `qlearning_dataset` does, those rows are dropped
and the row before becomes the episode's end. A terminal row's s' is never bootstrapped from.
"""
from __future__ import annotations

import http.client
import math
import os
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from geo_common.atomic import atomic_path, write_error
from geo_common.errors import UserError
from geo_data.hdf5 import check_file, read_file
from geo_data.manifest import committed, verify
from geo_data.registry import TASKS, DatasetInfo, regeneration_path, store_dir
from geo_data.scores import evaluation_env
from geo_data.transitions import PENALISED_COPY, Transitions, as_flags

AGENTS = ("hopper", "walker2d", "halfcheetah", "ant")
KINDS = ("random", "medium", "expert", "medium-replay", "medium-expert", "full-replay")
BASE_URL = "http://rail.eecs.berkeley.edu/datasets/offline_rl/gym_mujoco_v2/"
DOWNLOAD_TIMEOUT_S = 3600.0  # the whole download: D4RL's largest files are ~1-2 GB
STALL_TIMEOUT_S = 60.0  # no byte for this long: the server has gone silent


def d4rl_filename(name: str) -> str:
    """D4RL's file name for a dataset name: hopper-medium-replay-v2 → hopper_medium_replay-v2.hdf5."""
    stem, version = name.rsplit("-", 1)
    return f"{stem.replace('-', '_')}-{version}.hdf5"


NAMES = tuple(f"{agent}-{kind}-v2" for agent in AGENTS for kind in KINDS)
DATASET_URLS = {name: BASE_URL + d4rl_filename(name) for name in NAMES}
BY_FILENAME = {d4rl_filename(name): name for name in NAMES}  # D4RL's file name → its dataset


def env_id_for(name: str, metadata: dict[str, Any] | None = None) -> str | None:
    """The Gymnasium environment a dataset is evaluated in: its file's metadata/env_id when it records one
    (a local regeneration does), else by name: D4RL's `*-v2` files → the v4 env of their collection model
    (`Walker2d-v4`), other names of a MuJoCo family → its v5 env; None for tasks without one here."""
    return evaluation_env(name, (metadata or {}).get("env_id"))


def search_dirs() -> list[Path]:
    dirs = [Path(os.environ["D4RL_DATASET_DIR"]).expanduser()] if os.environ.get("D4RL_DATASET_DIR") else []
    return dirs + [Path("~/.d4rl/datasets").expanduser(), store_dir()]


def download_dir() -> Path:
    return Path(os.environ["D4RL_DATASET_DIR"]).expanduser() if os.environ.get("D4RL_DATASET_DIR") else store_dir()


def locate(name: str) -> Path | None:
    """The first existing file for `name` in search_dirs(), or None."""
    filename = d4rl_filename(name)
    return next((d / filename for d in search_dirs() if (d / filename).is_file()), None)


def _unknown(name: str) -> UserError:
    return UserError(f"unknown D4RL dataset {name!r}; known: {', '.join(NAMES)}")


class _Deadline(Exception):
    pass


def download(name: str, dest_dir: str | Path | None = None, timeout: float = DOWNLOAD_TIMEOUT_S,
             stall_timeout: float = STALL_TIMEOUT_S, progress: bool = True) -> Path:
    """Download `name` from D4RL's address into dest_dir (default download_dir()) and check it.

    `timeout`: seconds for the whole download (connection included); `stall_timeout`: seconds without a
    single byte (connecting, or mid-transfer) before giving up. A server that trickles bytes hits the
    first, one that goes silent the second; either ends in a UserError. The bytes go to a temp file beside
    the target, renamed only once complete and readable as a D4RL HDF5 file, so an interrupted or bad
    download never leaves a file under D4RL's name.
    """
    if name not in DATASET_URLS:
        raise _unknown(name)
    for flag, value in (("timeout", timeout), ("stall timeout", stall_timeout)):
        if not (value > 0 and math.isfinite(value)):  # inf would wait on a trickling server for ever
            raise UserError(f"the download {flag} must be a finite number of seconds > 0, got {value}")
    url = DATASET_URLS[name]
    target = Path(dest_dir).expanduser() if dest_dir is not None else download_dir()
    target = target / d4rl_filename(name)
    deadline = time.monotonic() + timeout
    received, total = 0, None
    with atomic_path(target) as tmp, open(tmp, "wb") as f:
        try:
            with urllib.request.urlopen(url, timeout=min(stall_timeout, timeout)) as response:
                total = int(response.headers.get("Content-Length") or 0) or None
                read = getattr(response, "read1", response.read)
                with tqdm(total=total, unit="B", unit_scale=True, desc=target.name, leave=False,
                          disable=not progress, mininterval=0.5) as bar:
                    while True:
                        left = deadline - time.monotonic()
                        if left <= 0:
                            raise _Deadline
                        _set_read_timeout(response, min(stall_timeout, left))
                        chunk = read(1 << 20)  # whatever has arrived: the deadline is checked between reads
                        if not chunk:
                            break
                        try:
                            f.write(chunk)
                        except OSError as exc:  # the local disk's (full, ...), not the network's
                            raise write_error(target, exc, "the download stopped") from None
                        received += len(chunk)
                        bar.update(len(chunk))
        except _Deadline:
            raise UserError(f"could not download {url}: not complete within the {timeout:g} s timeout (--timeout), "
                            f"{size_text(received)}{f' of {size_text(total)}' if total else ''} received") from None
        except TimeoutError:  # socket.timeout: a read waited stall_timeout (or the deadline) for a byte
            if time.monotonic() >= deadline - 0.05:
                raise UserError(f"could not download {url}: not complete within the {timeout:g} s timeout (--timeout), "
                                f"{size_text(received)}{f' of {size_text(total)}' if total else ''} received") from None
            raise UserError(f"could not download {url}: no data for {stall_timeout:g} s (--stall-timeout) after "
                            f"{size_text(received)}{f' of {size_text(total)}' if total else ''}") from None
        except (urllib.error.URLError, http.client.HTTPException, OSError) as exc:
            why = getattr(exc, "reason", exc)
            if isinstance(why, TimeoutError):
                raise UserError(f"could not download {url}: no answer within {min(stall_timeout, timeout):g} s") from None
            raise UserError(f"could not download {url}: {why}") from None
        f.close()
        if total is not None and received != total:
            raise UserError(f"download of {url} is incomplete: {received} of {total} bytes")
        check_file(tmp, where=url)
    return target


def _set_read_timeout(response, seconds: float) -> None:
    """The socket's timeout for the next read: the stall timeout, or less when the deadline is nearer."""
    sock = getattr(getattr(getattr(response, "fp", None), "raw", None), "_sock", None)
    if sock is not None:
        sock.settimeout(max(seconds, 0.01))


def size_text(n_bytes: int) -> str:
    """'512 B', '3.2 MiB': a byte count as people read it (downloads here, files in `geo-data list`)."""
    size = float(n_bytes)
    for unit in ("B", "KiB", "MiB"):
        if size < 1024:
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024
    return f"{size:.1f} GiB"


def _missing_message(name: str, reason: str) -> str:
    """What to do without D4RL's file: first what is here (the committed D4RL-sized regeneration of the task), then
    D4RL's own file, then making a regeneration (hours of SAC)."""

    family = name.rsplit("-", 1)[0]
    places = ", ".join(str(d) for d in search_dirs())
    head = f"{name}: D4RL's file {d4rl_filename(name)} is not on this machine (looked in {places}) and {reason}"
    fetch = (f"for D4RL's own file, `geo-data fetch {name}` where its server can be reached, or put the file in one of "
             "those folders (D4RL_DATASET_DIR chooses one)")
    if family not in TASKS:
        return f"{head}; {fetch} (`geo-data generate` cannot make {family}: it regenerates only {', '.join(TASKS)})"
    regenerated = regeneration_path(family, "d4rl-size")
    here = (f"; the D4RL-sized regeneration of {family} is committed here: --dataset {regenerated.stem} (a local SAC "
            "regeneration recorded for D4RL's number of steps, not D4RL's file)" if committed(regenerated) else "")
    return (f"{head}{here}; {fetch}; or regenerate one: `geo-data generate {family} --rule d4rl-size` "
            f"(SAC, hours on a CPU; it registers as {regenerated.stem})")


def load(name: str) -> Transitions:
    """Load a D4RL dataset by name: the local file if present, else a download."""
    path = locate(name)
    if path is None:
        try:
            path = download(name)
        except UserError as exc:
            raise UserError(_missing_message(name, f"the download failed ({exc})")) from None
    t = load_hdf5(path, name=name)
    if t.metadata.get("generated_locally"):
        raise UserError(f"{path} is a local regeneration (metadata/generated_locally), not D4RL's {name}; "
                        f"load it by its path or its own name instead")
    if t.penalised_copy:  # rewards r − P under D4RL's name would train every algorithm on the penalty
        raise UserError(f"{path} is a penalised copy (geo-data export; metadata/{PENALISED_COPY}), not D4RL's {name}; "
                        f"load it by its path instead")
    return t


def datasets() -> list[DatasetInfo]:
    return [
        DatasetInfo(name=name, source="D4RL", load=lambda name=name: load(name), env_id=env_id_for(name),
                    description=f"D4RL gym-mujoco {name}", locate=lambda name=name: locate(name), downloadable=True)
        for name in NAMES
    ]


def load_hdf5(path: str | Path, name: str | None = None) -> Transitions:
    """A D4RL-layout HDF5 file (D4RL's own, or one written by the local regenerator) as Transitions; a file the
    store's manifest lists must be the one it records (geo_data.manifest.verify)."""
    path = Path(path).expanduser()
    verify(path)
    arrays, metadata = read_file(path)
    # A penalised copy under D4RL's file name is still no D4RL dataset: named by its file, never by D4RL's name.
    name = name or (None if PENALISED_COPY in metadata else BY_FILENAME.get(path.name)) or path.stem
    obs = arrays["observations"]
    terminals = as_flags(arrays["terminals"].reshape(-1), str(path), "terminals")
    timeouts = as_flags(arrays["timeouts"].reshape(-1), str(path), "timeouts") if "timeouts" in arrays else np.zeros_like(terminals)
    ends = terminals | timeouts
    extras = {key: a for key, a in arrays.items() if key.startswith("infos/")}
    if "next_observations" in arrays:
        keep = slice(None)
        next_obs = arrays["next_observations"]
    else:
        next_obs = np.concatenate([obs[1:], obs[-1:]])  # s_{i+1}; the last row's stand-in is dropped or terminal
        no_successor = ends & ~terminals
        no_successor[-1] |= not terminals[-1]
        keep = ~no_successor
        ends = ends | np.append(no_successor[1:], False)  # the row before a dropped end ends its episode
    return Transitions(
        observations=obs[keep],
        actions=arrays["actions"][keep],
        rewards=arrays["rewards"].reshape(-1)[keep],
        next_observations=next_obs[keep],
        terminals=terminals[keep],
        episode_ends=ends[keep],
        name=name,
        env_id=env_id_for(name, metadata),
        extras={key: a[keep] for key, a in extras.items()},
        metadata=metadata,
        source=str(path),
    )
