"""The data options of the commands that read --data: --keys and --action-low/--action-high."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.data.test_io import d4rl_arrays, write_npz
from tests.pipeline.test_cli import invoke


@pytest.fixture
def dones_file(tmp_path: Path) -> Path:
    arrays = d4rl_arrays()
    arrays["dones"] = arrays.pop("terminals")
    return write_npz(tmp_path / "dones.npz", arrays)


def test_a_file_with_dones_names_them_and_keys_map_them(dones_file: Path) -> None:
    code, output = invoke("info", "--data", dones_file)
    assert code == 2 and "ignored ['dones']" in output and "--keys" in output, output
    code, output = invoke("info", "--data", dones_file, "--keys", "dones=terminals")
    assert code == 0, output
    assert json.loads(output[output.index("{") :])["n_transitions"] == 20


def test_inferred_bounds_are_printed_and_given_ones_replace_them(tmp_path: Path) -> None:
    data = write_npz(tmp_path / "d.npz", d4rl_arrays())
    with pytest.warns(UserWarning, match="Box bounds inferred from the data's range"):
        code, output = invoke("info", "--data", data)
    assert code == 0, output
    code, output = invoke("info", "--data", data, "--action-low", "-1,-1", "--action-high", "1,1")
    assert code == 0, output
    spec = json.loads(output[output.index("{") :])["action_spec"]
    assert spec["low"] == [-1.0, -1.0] and spec["high"] == [1.0, 1.0]


# Bounds a user may get wrong, and what the one error line names.
BAD_BOUNDS: dict[str, tuple[list[str], list[str]]] = {
    "low alone": (["--action-low", "-1,-1"], ["go together"]),
    "not numbers": (["--action-low", "a,b", "--action-high", "1,1"], ["--action-low", "numbers"]),
    "uneven": (["--action-low", "-1", "--action-high", "1,1"], ["as many numbers"]),
    "low above high": (["--action-low", "1,1", "--action-high", "0,2"], ["low bound"]),
    "too narrow": (["--action-low", "-0.1,-0.1", "--action-high", "0.1,0.1"], ["Box bounds"]),
    "wrong dim": (["--action-low", "-1", "--action-high", "1"], ["actions"]),
    "bad pair": (["--keys", "dones"], ["FILE_KEY=KEY"]),
}


@pytest.mark.parametrize("case", sorted(BAD_BOUNDS))
def test_bad_data_options_give_one_error_line(case: str, tmp_path: Path) -> None:
    args, expected = BAD_BOUNDS[case]
    data = write_npz(tmp_path / "d.npz", d4rl_arrays())
    code, output = invoke("info", "--data", data, *args)
    assert code == 2 and output.startswith("error:"), output
    assert len(output.strip().splitlines()) == 1, output
    for fragment in expected:
        assert fragment in output, output
