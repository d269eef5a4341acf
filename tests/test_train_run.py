"""End-to-end training runs: outputs, config errors, resume equivalence, corrupt checkpoints, Ctrl-C."""

from __future__ import annotations

import signal
import sys
from pathlib import Path

import pytest
import torch
from helpers import ROOT, load_script, read_rows, strip_timing, tiny_minefield

from torchrl_falcon import provenance
from torchrl_falcon.checkpoint import CheckpointError, previous_path
from torchrl_falcon.config import ConfigError
from torchrl_falcon.trainer import CHECKPOINT_NAME, FalconTrainer, load_train_config

TINY = tiny_minefield("epsilon.decay=0.02")
train_script = load_script("train_script")


def tiny_cfg(*extra: str):
    return load_train_config(None, [*TINY, *extra])


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "cfg.yaml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    ("text", "overrides", "expect"),
    [
        ("run:\n  trials: 10\nfalcon:\n  rhoo: [0.5, 0.2, 0.5]\n", [], ["falcon.rhoo", "did you mean 'falcon.rho'"]),
        ("run:\n  trials: ten\n", [], ["run.trials", "expected int", "'ten'"]),
        ("falcon:\n  td_alpha: 1.5\n", [], ["falcon.td_alpha", "1.5", "0.0 <= value <= 1.0"]),
        ("{}\n", ["falcon.td_rule=bounded_qq"], ["falcon.td_rule", "did you mean 'bounded_q'"]),
        ("env:\n  n_agents: 0\n", [], ["env.n_agents: value 0 is out of range", "allowed: 1 <= value <= 65536"]),
        ("{}\n", ["logger.block_trial=10"], ["did you mean 'logger.block_trials'"]),
    ],
)
def test_config_errors_stop_before_any_work(tmp_path, capsys, text, overrides, expect) -> None:
    cfg = write(tmp_path, text)
    logdir = tmp_path / "runs"
    args = ["--config", str(cfg), "--logdir", str(logdir), "--quiet"]
    for o in overrides:
        args += ["--set", o]
    assert train_script.main(args) == train_script.EXIT_CONFIG
    err = capsys.readouterr().err
    for e in expect:
        assert e in err
    assert not logdir.exists()  # nothing was created


def test_shipped_configs_validate() -> None:
    names = sorted(p.name for p in (ROOT / "configs").glob("*.yaml"))
    paper = {f"{t}_{n}agents.yaml" for t in ("navigation", "pursuit") for n in (1, 2, 4, 8)}
    assert {"quick.yaml"} | paper | {f"tuned_{p}" for p in paper} <= set(names)
    for name in names:
        cfg = load_train_config(ROOT / "configs" / name)
        if name not in paper and not name.startswith("tuned_"):
            continue  # quick.yaml and other algorithms' configs: validating is the check
        task, agents = name.removeprefix("tuned_").split("_")[:2]
        assert cfg.env.task == task and cfg.env.n_agents == int(agents.removesuffix("agents.yaml"))
        if task == "navigation":
            assert cfg.run.trials == 2000
        assert cfg.falcon.td_rule == "bounded_q" and cfg.epsilon.initial == 0.6 and cfg.epsilon.decay == 0.002
        if name in paper:  # the paper's parameters, read literally (section 4.1)
            assert cfg.falcon.rho == (0.5, 0.2, 0.5) and cfg.falcon.alpha == (0.001,) * 3
            assert cfg.env.reward_mode == "immediate" and cfg.falcon.reward_learning == "fuzzy_and"
            assert cfg.falcon.failure_target == "td" and not cfg.agents.shared
            assert cfg.env.move_order == ("sequential" if cfg.env.n_agents > 1 else "simultaneous")
            assert cfg.env.agent_sonar_range is None
        else:  # the documented changes of docs/results.md, sections 2-4
            team = cfg.env.n_agents > 1
            rho_s = {("navigation", True): 0.925, ("navigation", False): 0.9, ("pursuit", True): 0.89, ("pursuit", False): 0.85}[task, team]
            assert cfg.falcon.discount == (0.99 if task == "pursuit" or not team else 0.95)
            assert cfg.falcon.rho == (rho_s, 0.2, 0.8) and cfg.falcon.alpha == (1.0,) * 3
            assert cfg.env.reward_mode == "delayed" and cfg.falcon.reward_learning == "overwrite"
            assert cfg.falcon.predict_vigilance == "action" and cfg.falcon.failure_target == "reward"
            assert cfg.agents.shared == team
            if team:  # section 5: turns, proximity agent sonars, every part complement-coded
                assert cfg.env.move_order == "sequential" and cfg.env.agent_sonar_range == 1
                assert cfg.agents.complement_parts is None and cfg.falcon.state_complement
            else:
                assert cfg.agents.complement_parts == ["mine_sonar", "target_bearing", "target_range"]


def test_resume_refuses_config_and_missing_dir(tmp_path, capsys) -> None:
    assert train_script.main(["--resume", str(tmp_path / "nope")]) == train_script.EXIT_CONFIG
    assert "no config.yaml" in capsys.readouterr().err


# --------------------------------------------------------------------------- end to end
def test_tiny_run_writes_outputs(tmp_path, capsys) -> None:
    cfg_path = tmp_path / "tiny.yaml"
    cfg_path.write_text("run:\n  name: tiny\n")
    args = ["--config", str(cfg_path), "--logdir", str(tmp_path / "runs"), "--quiet"]
    for o in TINY[1:]:
        args += ["--set", o]
    assert train_script.main(args) == train_script.EXIT_OK
    (run_dir,) = (tmp_path / "runs" / "tiny").iterdir()
    assert (run_dir / "config.yaml").is_file()
    assert load_train_config(run_dir / "config.yaml").env.n_agents == 2  # the resolved config
    (entry,) = provenance.read(run_dir)  # the commit and versions that produced the run
    assert entry["commit"] == provenance.source_commit(ROOT)[0]  # this checkout's HEAD (None outside git)
    assert entry["versions"]["torch"] == torch.__version__ and entry["argv"]
    rows = read_rows(run_dir / "metrics.csv")
    assert [int(r["trials"]) for r in rows] == [10, 20, 30]
    assert set(rows[0]) >= {"trials", "success", "hit_mine", "collision", "timeout", "normalized_step", "nodes", "epsilon", "wall_s"}
    for r in rows:
        total = sum(float(r[k]) for k in ("success", "hit_mine", "collision", "timeout"))
        assert total == pytest.approx(1.0)  # navigation: every agent ends in exactly one way
    assert list(run_dir.glob("events.out.tfevents.*"))
    assert (run_dir / CHECKPOINT_NAME).is_file() and previous_path(run_dir / CHECKPOINT_NAME).is_file()
    out = capsys.readouterr().err
    assert "trials     10" in out and "done: 30 trials" in out

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"images": 0, "scalars": 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in ("train/success_rate", "train/hit_mine_rate", "train/collision_rate", "train/timeout_rate",
                "falcon/num_nodes", "falcon/num_nodes/agent_0", "falcon/num_nodes/agent_1", "policy/epsilon",
                "perf/decisions_per_s"):
        assert tag in tags, tag
    assert [e.step for e in acc.Scalars("train/success_rate")] == [10, 20, 30]
    assert "field/trails" in acc.Tags()["images"]


def _uninterrupted(tmp_path: Path, extra=()) -> tuple[list, FalconTrainer]:
    trainer = FalconTrainer(tiny_cfg(*extra), tmp_path / "full", quiet=True, stream=sys.stdout)
    result = trainer.train()
    assert result.status == "completed"
    return read_rows(tmp_path / "full" / "metrics.csv"), trainer


@pytest.mark.parametrize(
    "stop_step, extra",
    [
        (37, ()),  # mid-trial, mid-block, after the first checkpoint
        # turns (the env's `turn` is checkpointed with the rest of its state), one shared network
        (62, ("env.move_order=sequential", "agents.shared=true")),
    ],
)
def test_resume_gives_the_same_run(tmp_path, stop_step, extra) -> None:
    full_rows, full = _uninterrupted(tmp_path, extra)

    def stop(tr: FalconTrainer) -> None:
        if tr.env_steps == stop_step:
            tr.request_stop("test stop")

    run_dir = tmp_path / "part"
    part = FalconTrainer(tiny_cfg(*extra), run_dir, quiet=True, callbacks=[stop], stream=sys.stdout)
    assert part.train().status == "interrupted"
    assert 0 < part.trials < 30
    if extra:  # stopped mid-round: agent 1 moves next in both fields
        assert part.env.dynamics.turn.tolist() == [1, 1]
    resumed = FalconTrainer(tiny_cfg(*extra), run_dir, resume=True, quiet=True, stream=sys.stdout)
    assert resumed.env_steps == stop_step
    assert len(provenance.read(run_dir)) == 2  # the first start and the resume
    assert resumed.train().status == "completed"
    assert strip_timing(read_rows(run_dir / "metrics.csv")) == strip_timing(full_rows)
    assert resumed.env_steps == full.env_steps
    n = int(full.policy.num_nodes.max())
    assert torch.equal(resumed.policy.num_nodes, full.policy.num_nodes)
    assert torch.equal(resumed.policy.falcon.art.weight[:, :n], full.policy.falcon.art.weight[:, :n])


def test_corrupt_checkpoint_is_reported_and_previous_kept(tmp_path, capsys) -> None:
    run_dir = tmp_path / "run"
    FalconTrainer(tiny_cfg(), run_dir, quiet=True, stream=sys.stdout).train()
    ckpt = run_dir / CHECKPOINT_NAME
    prev = previous_path(ckpt)
    good = prev.read_bytes()
    ckpt.write_bytes(ckpt.read_bytes()[: ckpt.stat().st_size // 2])  # truncated
    with pytest.raises(CheckpointError, match="truncated") as info:
        FalconTrainer(tiny_cfg(), run_dir, resume=True, quiet=True)
    assert str(prev) in str(info.value)  # tells where the previous good one is
    assert prev.read_bytes() == good
    assert train_script.main(["--resume", str(run_dir), "--quiet"]) == train_script.EXIT_CHECKPOINT
    assert "truncated" in capsys.readouterr().err
    # the kept previous checkpoint is usable
    prev.replace(ckpt)
    resumed = FalconTrainer(tiny_cfg("run.trials=40"), run_dir, resume=True, quiet=True, stream=sys.stdout)
    assert resumed.trials == 20 and resumed.train().status == "completed"


def test_ctrl_c_saves_checkpoint_and_exits_cleanly(tmp_path) -> None:
    """A real SIGINT (first Ctrl-C) and a KeyboardInterrupt at a step boundary both checkpoint."""

    def sigint(tr: FalconTrainer) -> None:
        if tr.env_steps == 15:
            signal.raise_signal(signal.SIGINT)

    run_dir = tmp_path / "sig"
    before = signal.getsignal(signal.SIGINT)  # SIG_IGN when the suite runs in a background job
    tr = FalconTrainer(tiny_cfg(), run_dir, quiet=True, callbacks=[sigint], stream=sys.stdout)
    result = tr.train()
    assert result.status == "interrupted" and tr.env_steps == 15
    assert signal.getsignal(signal.SIGINT) is before  # the caller's handler is restored
    again = FalconTrainer(tiny_cfg(), run_dir, resume=True, quiet=True)
    assert again.env_steps == 15 and again.trials == tr.trials

    def kbi(tr: FalconTrainer) -> None:
        if tr.env_steps == 5:
            raise KeyboardInterrupt

    run_dir = tmp_path / "kbi"
    tr = FalconTrainer(tiny_cfg(), run_dir, quiet=True, callbacks=[kbi], stream=sys.stdout)
    assert tr.train().status == "interrupted"
    assert FalconTrainer(tiny_cfg(), run_dir, resume=True, quiet=True).env_steps == 5


def test_config_error_type() -> None:
    with pytest.raises(ConfigError):
        tiny_cfg("run.trials=0")


def test_provenance_names_the_commit_and_refuses_a_corrupt_file(tmp_path) -> None:
    import subprocess

    repo = tmp_path / "repo"
    (repo / "pkg").mkdir(parents=True)
    (repo / "pkg" / "mod.py").write_text("x = 1\n")
    git = ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "init", "-q"], check=True)
    subprocess.run([*git, "add", "."], check=True)
    subprocess.run([*git, "commit", "-q", "-m", "one"], check=True)
    head = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    assert provenance.source_commit(repo / "pkg") == (head, False)
    (repo / "pkg" / "mod.py").write_text("x = 2\n")
    assert provenance.source_commit(repo / "pkg") == (head, True)  # tracked file changed
    (repo / "venv").mkdir()  # an untracked folder inside the checkout (a wheel in a venv) is not its code
    assert provenance.source_commit(repo / "venv") == (None, False)

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    assert provenance.run_commit(run_dir) is None  # a run dir from before provenance.json
    provenance.record(run_dir)
    provenance.record(run_dir)
    assert len(provenance.read(run_dir)) == 2
    (run_dir / provenance.PROVENANCE_NAME).write_text("{not json")
    with pytest.raises(ValueError, match=r"provenance\.json is not valid JSON"):
        provenance.read(run_dir)


def test_env_data_outside_the_config_is_exit_7_with_one_line(tmp_path, capsys) -> None:
    """MountainCar pays -1 per step: outside the default falcon.q_range [0, 1]. Found only once the
    env runs; it was a traceback and exit 1 ("internal error"), it is one line naming the key."""
    cfg = write(tmp_path, "run: {name: mc, trials: 3}\nenv: {kind: gym, id: MountainCar-v0}\nlogger: {tensorboard: false}\n")
    rc = train_script.main(["--config", str(cfg), "--logdir", str(tmp_path / "runs"), "--quiet"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error")]
    assert rc == train_script.EXIT_DATA == 7
    assert len(err) == 1 and "reward has value -1" in err[0] and "falcon.q_range" in err[0], err
    assert "internal error" not in err[0]
