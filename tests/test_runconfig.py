"""`bench run --config FILE` (TOML): the file's values stand for flags, flags given on the command line win,
and a bad file is one line and exit 2; `bench --version`; every option's help states its default and
every command's help ends with examples."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from bench.cli import _parser, main
from bench.cli_parser import EXAMPLES

ROOT = Path(__file__).resolve().parent.parent


def plan(capfd, *argv) -> tuple[int, dict | None, str]:
    rc = main(["run", *map(str, argv), "--dry-run", "--json"])
    out, err = capfd.readouterr()
    return rc, (json.loads(out) if rc == 0 else None), err


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "sweep.toml"
    path.write_text(text)
    return path


def test_a_config_file_plans_what_its_flags_plan_and_flags_win(tmp_path, capfd):
    cfg = write(tmp_path, 'suite = "toy"\nmethods = ["dppo", "grpo"]\ntasks = "bandit"\nseeds = 2\n'
                          f'budget = "smoke"\nresults = "{tmp_path / "r"}"\n'
                          '[set]\n"dppo.actor_lr" = 3e-5\n"policy.denoising_steps" = 4\n')
    rc, from_file, err = plan(capfd, "--config", cfg)
    assert rc == 0, err
    rc, from_flags, err = plan(capfd, "--suite", "toy", "--methods", "dppo,grpo", "--tasks", "bandit", "--seeds", 2,
                               "--budget", "smoke", "--results", tmp_path / "r", "--set", "dppo.actor_lr=3e-5",
                               "--set", "policy.denoising_steps=4")
    assert rc == 0, err
    assert from_file == from_flags and len(from_file["trials"]) == 4
    rc, fewer, err = plan(capfd, "--config", cfg, "--seeds", 1, "--set", "policy.denoising_steps=5")  # flags win
    assert rc == 0, err
    assert len(fewer["trials"]) == 2
    rc, again, _ = plan(capfd, "--config", cfg, "--seeds", 1)
    keys = lambda p: {b["cache_key"] for b in p["pretraining"]}  # noqa: E731
    assert keys(again) <= keys(from_file) and not keys(fewer) & keys(from_file)  # the command line's --set came last


def test_the_effective_config_is_echoed(tmp_path, capfd):
    cfg = write(tmp_path, 'suite = "toy"\nmethods = "dppo"\nbudget = "smoke"\n[set]\nactor_lr = 1e-4\n')
    assert main(["run", "--config", str(cfg), "--results", str(tmp_path / "r"), "--dry-run"]) == 0
    first = capfd.readouterr().out.splitlines()[0]
    assert first == f"config: suite=toy, methods=dppo, budget=smoke, results={tmp_path / 'r'}, set actor_lr=0.0001"


@pytest.mark.parametrize("text, needle", [
    ('suite = "toy"\nmethod = "dppo"\n', "unknown key 'method'"),
    ('suite = "toy"\nmethods = "dppo"\nseeds = "two"\n', "seeds must be a int"),
    ('suite = "toy"\nmethods = [dppo]\n', "not valid TOML"),
    ('methods = "dppo"\n', "needs --suite"),
])
def test_a_bad_config_file_is_one_line_and_exit_2(text, needle, tmp_path, capfd):
    cfg = write(tmp_path, text)
    rc = main(["run", "--config", str(cfg), "--results", str(tmp_path / "r")])
    err = capfd.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "r").exists()
    rc = main(["run", "--config", str(tmp_path / "missing.toml")])
    assert rc == 2 and "cannot read it" in capfd.readouterr().err


def test_the_committed_leaderboard_is_defined_by_its_config_file(capfd):
    cfg = ROOT / "configs" / "leaderboard-quick.toml"
    data = tomllib.loads(cfg.read_text())
    assert data["budget"] == "quick" and data["methods"] == "all" and data["seeds"] == 5
    assert "--config \"$CONFIG\"" in (ROOT / "scripts" / "leaderboard.sh").read_text()
    rc, out, err = plan(capfd, "--config", cfg, "--suite", "metaworld", "--seeds", 1)
    assert rc == 0, err
    assert {t["budget"] for t in out["trials"]} == {"quick"}


def test_version_and_help(capfd):
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0 and capfd.readouterr().out.startswith("bench (diffrl-bench) ")
    sub = next(a for a in _parser()._actions if a.dest == "cmd")
    assert set(sub.choices) == set(EXAMPLES)
    for name, parser in sub.choices.items():
        text = parser.format_help()
        assert text.rstrip().endswith(EXAMPLES[name][-1]), name
        for action in parser._actions:
            if action.default not in (None, False, [], "==SUPPRESS==") and action.option_strings:
                assert "default" in parser._get_formatter()._get_help_string(action), (name, action.dest)
