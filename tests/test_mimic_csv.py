"""The MIMIC cohort CSV loader on small files of the public pipelines' layout, good and bad."""
import numpy as np
import pytest

from geo_common.errors import UserError
from geo_data.mimic_csv import load_csv
from geo_data.registry import load_dataset

HEADER = "traj,step,m:presumed_onset,m:charttime,o:gender,o:age,o:HR,a:action,r:reward"
# Three stays, rows deliberately out of order: traj 7 (3 steps, survives), 2 (2 steps, dies), 9 (1 step).
ROWS = [
    "7,1,0,2150-01-01 04:00,1,60.5,90,6,0",
    "2,0,0,2150-02-01 00:00,0,71.0,120,0,0",
    "7,0,0,2150-01-01 00:00,1,60.5,100,24,0",
    "9,0,0,2150-03-01 00:00,0,30.0,80,12,1",
    "2,1,0,2150-02-01 04:00,0,71.0,130,3,-1",
    "7,2,0,2150-01-01 08:00,1,60.5,85,1,1",
]


def write(tmp_path, text, name="cohort.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_loads_sorted_stays_with_next_rows_and_terminal_ends(tmp_path):
    t = load_dataset(write(tmp_path, "\n".join([HEADER, *ROWS]) + "\n"))
    assert t.action_kind == "discrete" and t.n_actions == 25 and t.action_encoding == "dose-levels-5x5"
    assert t.metadata["features"] == ["gender", "age", "HR"] and t.obs_dim == 3
    # Sorted by (traj, step): 2/0, 2/1, 7/0, 7/1, 7/2, 9/0.
    np.testing.assert_array_equal(t.extras["traj"], [2, 2, 7, 7, 7, 9])
    np.testing.assert_array_equal(t.extras["step"], [0, 1, 0, 1, 2, 0])
    np.testing.assert_array_equal(t.extras["patient"], [0, 0, 1, 1, 1, 2])
    np.testing.assert_array_equal(t.observations[:, 2], [120, 130, 100, 90, 85, 80])
    np.testing.assert_array_equal(t.actions, [0, 3, 24, 6, 1, 12])
    np.testing.assert_array_equal(t.rewards, [0, -1, 0, 0, 1, 1])
    np.testing.assert_array_equal(t.terminals, [False, True, False, False, True, True])
    np.testing.assert_array_equal(t.episode_ends, t.terminals)
    # Next observation = next row of the same stay; a stay's last row repeats its own observation.
    np.testing.assert_array_equal(t.next_observations[:, 2], [130, 130, 90, 85, 85, 80])
    np.testing.assert_array_equal(t.action_features()[2], [4, 4])  # 24 = fluid 4, vaso 4


def test_split_is_a_seeded_permutation_of_stays(tmp_path):
    rows = [f"{p},{s},0,x,{p % 2},{p},{s},{(p + s) % 25},{int(s == 2)}" for p in range(100) for s in range(3)]
    path = write(tmp_path, "\n".join([HEADER, *rows]))
    t = load_dataset(path)
    split, patient = t.extras["split"], t.extras["patient"]
    per_stay = np.zeros((100, 3), bool)
    per_stay[patient, split] = True
    assert (per_stay.sum(1) == 1).all()
    assert np.bincount(per_stay.argmax(1)).tolist() == [70, 10, 20]
    np.testing.assert_array_equal(load_dataset(path).extras["split"], split)  # seeded: the same each load
    assert not np.array_equal(per_stay.argmax(1)[:70], np.zeros(70))  # a permutation, not the first 70


@pytest.mark.parametrize(
    "text, problem",
    [
        ("\x00\x01\x02garbage\xff", "not a readable CSV|missing column"),
        ("traj,step,o:HR,r:reward\n1,0,80,1\n", "missing column.*a:action"),
        ("traj,step,m:x,a:action,r:reward\n1,0,0,0,1\n", "no state columns"),
        (HEADER + "\n", "no data rows"),
        (HEADER + "\n1,0,0,t,0,50,,3,1\n", "'o:HR' has an empty, NaN or inf value"),
        (HEADER + "\n1,0,0,t,0,50,abc,3,1\n", "'o:HR' must be numeric"),
        (HEADER + "\n1,0,0,t,0,50,80,25,1\n", "a:action must be integers 0..24"),
        (HEADER + "\n1,0,0,t,0,50,80,2.5,1\n", "a:action must be integers"),
        (HEADER + "\n1,0,0,t,0,50,80,2,0\n1,0,0,t,0,50,81,2,1\n", "traj 1 has step 0 twice"),
        ("traj,step,o:hr,o:hr,a:action,r:reward\n1,0,5,7,0,0\n", "'o:hr' appear more than once"),
    ],
)
def test_bad_files_name_the_file_and_the_problem(tmp_path, text, problem):
    path = tmp_path / "bad.csv"
    path.write_bytes(text.encode("latin-1"))
    with pytest.raises(UserError, match=problem) as err:
        load_dataset(path)
    assert str(path) in str(err.value)


def test_missing_file(tmp_path):
    with pytest.raises(UserError, match="no such file"):
        load_csv(tmp_path / "absent.csv")


def test_a_column_the_loader_does_not_read_may_repeat(tmp_path):
    path = tmp_path / "extra.csv"  # trailing empty headers and a repeated bookkeeping column: nothing the loader takes
    path.write_text("traj,step,o:hr,a:action,r:reward,m:x,m:x,,\n1,0,5,0,0,1,1,,\n1,1,6,1,1,1,1,,\n")
    assert len(load_dataset(path)) >= 1
