"""What the CLIs say when something is off: warnings as one `warning:` line in words, and an error for a missing D4RL
file that names what this checkout has (the committed regeneration) before what it would take to get D4RL's."""
from __future__ import annotations

import warnings

import pytest

from geo_common.errors import one_line_warnings


def test_a_warning_inside_a_cli_is_one_line_in_words(capsys):
    with one_line_warnings():
        warnings.warn("first line\nsecond line", UserWarning)
    err = capsys.readouterr().err
    assert err == "warning: first line second line\n"
    assert warnings.showwarning is not None and warnings.showwarning.__module__ == "warnings"  # Python's own, restored


def test_geo_train_says_no_ood_signal_in_one_line(tmp_path, capsys):
    from penalty_builder.build import build_table
    from test_geo_train import collected_hopper
    from trainer.cli import entry

    data, tiny = collected_hopper(tmp_path, 300)
    table = build_table(str(data), out=tmp_path / "t.parquet", index="flat", progress=False)
    (tmp_path / "t.faiss").unlink()  # the index the OOD signal scores against
    entry(["--penalties", str(table), "--dataset", str(data), "--config", str(tiny), "--steps", "2", "--eval-every", "2",
           "--eval-episodes", "1", "--eval-max-steps", "5", "--out", str(tmp_path / "run"), "--no-progress"])
    err = capsys.readouterr().err
    said = [line for line in err.splitlines() if "no OOD signal" in line]
    assert len(said) == 1 and said[0].startswith("warning: no OOD signal: "), err
    assert "UserWarning" not in err and ".py:" not in err and "warnings.warn(" not in err, err
