"""The import graph of the command line: `gamps --help`, every `gamps COMMAND --help`
and `gamps ls` load none of the heavy libraries (issue 11: help under 0.3 s, ls under
0.8 s); a computing command still runs torch with one thread."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

HEAVY = ("torch", "scipy", "pandas", "matplotlib", "pyarrow")

COMMANDS = ["collect", "fit-model", "evaluate-gradient", "train", "ls", "show", "export", "check", "report",
            "report table1", "report curves", "report summary", "report weights", "report html"]

# Runs the CLI in this process and prints, as json, the modules loaded and (if torch was)
# its thread count; exits with the CLI's code.
PROBE = """
import atexit, json, sys
def _dump():
    t = sys.modules.get("torch")
    print("\\nMODULES " + json.dumps({"modules": sorted(sys.modules),
                                     "threads": t.get_num_threads() if t is not None else None}))
atexit.register(_dump)
from gamps_cli.cli import main
sys.argv = ["gamps"] + sys.argv[1:]
main()
"""


def probe(args: list[str], tmp_path, env_extra: dict | None = None) -> tuple[int, dict, str]:
    env = {"GAMPS_HOME": str(tmp_path / "home"), "GAMPS_DB": f"sqlite:///{tmp_path / 'gamps.db'}",
           "PATH": "/usr/bin:/bin", **(env_extra or {})}
    p = subprocess.run([sys.executable, "-c", PROBE, *args], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=300)
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("MODULES ")][-1]
    return p.returncode, json.loads(line[len("MODULES "):]), p.stdout + p.stderr


def heavy_in(modules: list[str]) -> list[str]:
    return sorted({m.split(".")[0] for m in modules} & set(HEAVY))


def test_top_level_help_imports_no_heavy_library(tmp_path):
    code, got, text = probe(["--help"], tmp_path)
    assert code == 0 and "collect" in text
    assert heavy_in(got["modules"]) == []


@pytest.mark.parametrize("command", COMMANDS)
def test_command_help_imports_no_heavy_library(command, tmp_path):
    code, got, text = probe([*command.split(), "--help"], tmp_path)
    assert code == 0 and "Usage" in text, text
    assert heavy_in(got["modules"]) == [], command


@pytest.mark.parametrize("what", ["runs", "datasets", "models"])
def test_ls_of_an_empty_store_imports_no_heavy_library(what, tmp_path):
    code, got, text = probe(["ls", what], tmp_path)
    assert code == 0, text
    assert heavy_in(got["modules"]) == [], what


def test_collect_runs_torch_with_one_thread(tmp_path):
    code, got, text = probe(["collect", "gridworld", "--n", "5", "--seed", "0"], tmp_path)
    assert code == 0, text
    assert "torch" in got["modules"] and got["threads"] == 1


def test_the_thread_count_follows_GAMPS_TORCH_THREADS(tmp_path):
    code, got, text = probe(["collect", "gridworld", "--n", "5", "--seed", "0"], tmp_path, {"GAMPS_TORCH_THREADS": "2"})
    assert code == 0, text
    assert got["threads"] == 2


def test_static_names_equal_the_registries():
    from gamps_cli.domains import domain_names
    from gamps_cli.names import DOMAIN_NAMES, WEIGHTINGS
    from gamps_cli.weighting import WEIGHTINGS as REGISTERED

    assert DOMAIN_NAMES == tuple(domain_names())
    assert WEIGHTINGS == REGISTERED


def test_a_report_that_loads_torch_runs_it_with_one_thread(tmp_path):
    """Commands that do not set the thread count themselves (reports, check) still run
    torch with one thread if they load it (OMP_NUM_THREADS, set before torch loads)."""
    code, got, text = probe(["collect", "gridworld", "--n", "20", "--seed", "0"], tmp_path)
    assert code == 0, text
    code, got, text = probe(["report", "weights", "--n", "20", "--out", str(tmp_path / "figs")], tmp_path)
    assert code == 0, text
    code, got, text = probe(["show", "1", "--kind", "dataset"], tmp_path)
    assert code == 0, text
    if "torch" in got["modules"]:
        assert got["threads"] == 1
    code, got, text = probe(["report", "curves", "--out", str(tmp_path / "figs")], tmp_path)  # no runs: an error
    assert code == 2 and "torch" in got["modules"] and got["threads"] == 1, text  # loaded for the env lookup
