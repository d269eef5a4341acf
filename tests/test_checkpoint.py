"""Tests for torchrl_falcon.checkpoint: atomic writes, the kept .prev file, clear load errors."""

from __future__ import annotations

import os
import random
import zipfile
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_falcon import checkpoint as ckpt
from torchrl_falcon.checkpoint import (
    FORMAT_VERSION,
    KIND,
    CheckpointError,
    latest_checkpoint,
    load_checkpoint,
    previous_path,
    save_checkpoint,
)


def rng_states() -> dict:
    gen = torch.Generator().manual_seed(1234)
    torch.rand(3, generator=gen)  # advance it a little
    return {
        "torch": torch.get_rng_state(),
        "generator": gen.get_state(),
        "python": random.getstate(),
        "numpy_legacy": np.random.get_state(),
        "numpy_dict": np.random.get_state(legacy=False),
        "numpy_generator": np.random.default_rng(7).bit_generator.state,  # 128-bit ints
    }


def full_state() -> dict:
    return {
        "trial": 1000,
        "epsilon": 0.05,
        "name": "run",
        "weights": torch.randn(4, 3),
        "nodes": torch.arange(5, dtype=torch.int64),
        "counters": OrderedDict(steps=12, hits=3),
        "history": [1, 2.5, None, True, (3, "x")],
        "dtype": torch.float64,
        "shape": torch.Size([2, 3]),
        "np_array": np.arange(6, dtype=np.float32).reshape(2, 3),
        "np_scalar": np.int64(42),
        "rng": rng_states(),
    }


def test_round_trip_values_and_types(tmp_path: Path) -> None:
    state = full_state()
    path = save_checkpoint(state, tmp_path / "checkpoint.pt")
    out = load_checkpoint(path)
    assert set(out) == set(state)
    assert torch.equal(out["weights"], state["weights"])
    assert out["nodes"].dtype == torch.int64
    assert out["counters"] == state["counters"] and type(out["counters"]) is OrderedDict
    assert out["history"] == [1, 2.5, None, True, (3, "x")]
    assert type(out["history"][4]) is tuple
    assert out["dtype"] is torch.float64 and out["shape"] == torch.Size([2, 3])
    assert out["np_array"].dtype == np.float32 and out["np_array"].shape == (2, 3)
    np.testing.assert_array_equal(out["np_array"], state["np_array"])
    assert type(out["np_scalar"]) is np.int64 and out["np_scalar"] == 42
    assert (out["trial"], out["epsilon"], out["name"]) == (1000, 0.05, "run")


def test_rng_states_restore_the_same_streams(tmp_path: Path) -> None:
    gen = torch.Generator().manual_seed(99)
    torch.rand(5, generator=gen)
    random.seed(5)
    np.random.seed(5)
    torch.manual_seed(5)
    npgen = np.random.default_rng(3)
    state = {
        "torch": torch.get_rng_state(),
        "generator": gen.get_state(),
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "numpy_generator": npgen.bit_generator.state,
    }
    path = save_checkpoint(state, tmp_path / "c.pt")
    expected = (
        torch.rand(4),
        torch.rand(4, generator=gen),
        [random.random() for _ in range(4)],
        np.random.rand(4),
        npgen.random(4),
    )
    out = load_checkpoint(path)  # weights_only=True inside
    assert isinstance(out["python"], tuple) and isinstance(out["python"][1], tuple)
    torch.set_rng_state(out["torch"])
    gen2 = torch.Generator()
    gen2.set_state(out["generator"])
    random.setstate(out["python"])
    np.random.set_state(out["numpy"])
    npgen2 = np.random.default_rng()
    npgen2.bit_generator.state = out["numpy_generator"]
    assert torch.equal(torch.rand(4), expected[0])
    assert torch.equal(torch.rand(4, generator=gen2), expected[1])
    assert [random.random() for _ in range(4)] == expected[2]
    np.testing.assert_array_equal(np.random.rand(4), expected[3])
    np.testing.assert_array_equal(npgen2.random(4), expected[4])


def test_file_has_markers_and_loads_with_plain_weights_only(tmp_path: Path) -> None:
    path = save_checkpoint({"a": 1, "rng": rng_states()}, tmp_path / "c.pt")
    raw = torch.load(path, weights_only=True)
    assert raw["kind"] == KIND
    assert raw["format_version"] == FORMAT_VERSION
    assert raw["payload"]["a"] == 1


def test_map_location_passed_through(tmp_path: Path) -> None:
    path = save_checkpoint({"t": torch.ones(2)}, tmp_path / "c.pt")
    assert load_checkpoint(path, map_location="meta")["t"].device.type == "meta"


def test_unsupported_values_rejected_at_save_before_touching_files(tmp_path: Path) -> None:
    path = save_checkpoint({"trial": 1}, tmp_path / "c.pt")
    with pytest.raises(TypeError, match=r"checkpoint value 'trainer\.seen' has type builtins\.set"):
        save_checkpoint({"trainer": {"seen": {1, 2}}}, path)
    with pytest.raises(TypeError, match=r"'paths\[0\]' has type pathlib\.\w*Path"):
        save_checkpoint({"paths": [tmp_path]}, path)
    with pytest.raises(TypeError, match="expects a dict"):
        save_checkpoint([1, 2], path)  # type: ignore[arg-type]
    assert load_checkpoint(path) == {"trial": 1}
    assert not previous_path(path).exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.pt"]  # no temp files left


# ---------------------------------------------------------------- atomicity and .prev


def test_previous_checkpoint_kept(tmp_path: Path) -> None:
    path = tmp_path / "checkpoint.pt"
    save_checkpoint({"trial": 100}, path)
    assert not previous_path(path).exists()
    save_checkpoint({"trial": 200}, path)
    save_checkpoint({"trial": 300}, path)
    assert previous_path(path) == tmp_path / "checkpoint.pt.prev"
    assert load_checkpoint(path)["trial"] == 300
    assert load_checkpoint(previous_path(path))["trial"] == 200
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt", "checkpoint.pt.prev"]


def test_keep_previous_false(tmp_path: Path) -> None:
    path = tmp_path / "c.pt"
    save_checkpoint({"trial": 1}, path)
    save_checkpoint({"trial": 2}, path, keep_previous=False)
    assert not previous_path(path).exists()


def test_crash_during_write_leaves_old_checkpoint(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "c.pt"
    save_checkpoint({"trial": 1}, path)
    save_checkpoint({"trial": 2}, path)

    def dying_save(obj, f, *args, **kwargs):
        f.write(b"PK\x03\x04partial")
        raise KeyboardInterrupt  # e.g. Ctrl-C or a kill mid-write

    monkeypatch.setattr(ckpt.torch, "save", dying_save)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint({"trial": 3}, path)
    monkeypatch.undo()
    assert load_checkpoint(path)["trial"] == 2
    assert load_checkpoint(previous_path(path))["trial"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.pt", "c.pt.prev"]


def test_damaged_current_file_is_not_rotated_over_good_prev(tmp_path: Path) -> None:
    path = tmp_path / "c.pt"
    save_checkpoint({"trial": 1}, path)
    save_checkpoint({"trial": 2}, path)
    path.write_bytes(path.read_bytes()[:50])  # current file damaged outside our control
    save_checkpoint({"trial": 3}, path)
    assert load_checkpoint(path)["trial"] == 3
    assert load_checkpoint(previous_path(path))["trial"] == 1  # not the broken one


def test_creates_parent_directories(tmp_path: Path) -> None:
    path = save_checkpoint({"a": 1}, tmp_path / "runs" / "x" / "ckpt" / "c.pt")
    assert load_checkpoint(path) == {"a": 1}


# ---------------------------------------------------------------- load errors


def test_truncated_checkpoint_clear_error_and_prev_still_loads(tmp_path: Path) -> None:
    path = tmp_path / "checkpoint.pt"
    save_checkpoint({"trial": 100, "w": torch.randn(50)}, path)
    save_checkpoint({"trial": 200, "w": torch.randn(50)}, path)
    size = path.stat().st_size
    with path.open("r+b") as f:
        f.truncate(size // 2)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    msg = str(info.value)
    assert f"checkpoint {path} is truncated ({size // 2} bytes" in msg
    prev = previous_path(path)
    assert f"the previous good checkpoint is kept at {prev}" in msg
    assert f"cp '{prev}' '{path}'" in msg and "--resume" in msg
    assert load_checkpoint(prev)["trial"] == 100


def test_truncated_by_a_few_bytes(tmp_path: Path) -> None:
    path = save_checkpoint({"trial": 1}, tmp_path / "c.pt")
    path.write_bytes(path.read_bytes()[:-5])
    with pytest.raises(CheckpointError, match="is truncated"):
        load_checkpoint(path)


def test_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "c.pt"
    path.write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"c\.pt is empty \(0 bytes\)") as info:
        load_checkpoint(path)
    assert "no previous checkpoint (c.pt.prev) exists; start the run again without --resume" in str(
        info.value
    )


def test_random_bytes(tmp_path: Path) -> None:
    path = tmp_path / "c.pt"
    path.write_bytes(b"\x00\x01garbage" + os.urandom(500))
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    msg = str(info.value)
    assert f"checkpoint {path} is not a checkpoint" in msg
    assert "does not start like a torch.save zip archive" in msg
    assert "first bytes b'\\x00\\x01ga'" in msg


def test_zip_that_is_not_a_torch_file(tmp_path: Path) -> None:
    path = tmp_path / "c.pt"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("hello.txt", "not a checkpoint")
    with pytest.raises(CheckpointError, match=r"is corrupt and cannot be read \(RuntimeError: "):
        load_checkpoint(path)


def test_corrupted_pickle_inside_archive(tmp_path: Path) -> None:
    path = save_checkpoint({"trial": 1}, tmp_path / "c.pt")
    data = bytearray(path.read_bytes())
    start = data.find(b"data.pkl") + len(b"data.pkl")  # local header name, then pickle data
    data[start + 40 : start + 60] = b"\xff" * 20
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"c\.pt (is corrupt|holds objects)"):
        load_checkpoint(path)


def test_valid_torch_file_without_marker(tmp_path: Path) -> None:
    path = tmp_path / "plain.pt"
    torch.save({"trial": 5, "weights": torch.ones(2)}, path)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    msg = str(info.value)
    assert "is a torch file but not a torchrl_falcon checkpoint" in msg
    assert "without the 'kind' and 'format_version' markers" in msg
    assert "save_checkpoint" in msg
    torch.save(torch.ones(3), path)
    with pytest.raises(CheckpointError, match=r"\(a Tensor without the 'kind'"):
        load_checkpoint(path)


def test_wrong_kind_and_newer_format(tmp_path: Path) -> None:
    path = tmp_path / "c.pt"
    torch.save({"kind": "other.tool", "format_version": 1, "payload": {}}, path)
    with pytest.raises(CheckpointError, match=f"has kind 'other.tool', expected '{KIND}'"):
        load_checkpoint(path)
    torch.save({"kind": KIND, "format_version": FORMAT_VERSION + 1, "payload": {}}, path)
    with pytest.raises(
        CheckpointError, match=f"format_version {FORMAT_VERSION + 1}, newer than .* upgrade"
    ):
        load_checkpoint(path)
    torch.save({"kind": KIND, "format_version": "1", "payload": {}}, path)
    with pytest.raises(CheckpointError, match="invalid format_version '1'"):
        load_checkpoint(path)


def test_unsafe_pickle_refused(tmp_path: Path) -> None:
    path = tmp_path / "c.pt"
    torch.save({"kind": KIND, "format_version": 1, "payload": {"p": Path("x")}}, path)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    msg = str(info.value)
    assert "refuses (Unsupported global: GLOBAL pathlib.PosixPath was not an allowed global by default)" in msg
    assert "not written by save_checkpoint" in msg
    # PyTorch's advice to load unsafely (weights_only=False, allow-listing globals) is not repeated
    assert "weights_only" not in msg and "safe_globals" not in msg and "trust" not in msg


def test_missing_required_keys(tmp_path: Path) -> None:
    path = save_checkpoint({"trial": 3, "rng": {}}, tmp_path / "c.pt")
    assert load_checkpoint(path, required_keys=["trial"])["trial"] == 3
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path, required_keys=["trial", "network", "counters"])
    msg = str(info.value)
    assert "lacks required keys ['network', 'counters'] (it has ['rng', 'trial'])" in msg


def test_missing_file_and_directory(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match=r"nope\.pt does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    with pytest.raises(CheckpointError, match="is not a file"):
        load_checkpoint(tmp_path)


def test_error_on_prev_file_says_no_older_one(tmp_path: Path) -> None:
    path = tmp_path / "c.pt.prev"
    path.write_bytes(b"")
    with pytest.raises(CheckpointError, match="already the kept previous checkpoint"):
        load_checkpoint(path)


def test_checkpoint_error_is_runtime_error() -> None:
    assert issubclass(CheckpointError, RuntimeError)


# ---------------------------------------------------------------- latest_checkpoint


def test_latest_checkpoint(tmp_path: Path) -> None:
    assert latest_checkpoint(tmp_path / "missing") is None
    assert latest_checkpoint(tmp_path) is None
    a = save_checkpoint({"t": 1}, tmp_path / "ckpt" / "trial_000100.pt")
    b = save_checkpoint({"t": 2}, tmp_path / "ckpt" / "trial_000200.pt")
    save_checkpoint({"t": 3}, b)  # creates trial_000200.pt.prev
    (tmp_path / "ckpt" / ".trial_000300.pt").write_bytes(b"temp")  # hidden temp: ignored
    os.utime(a, ns=(1_000_000_000, 1_000_000_000))
    os.utime(b, ns=(2_000_000_000, 2_000_000_000))
    assert latest_checkpoint(tmp_path) == b
    os.utime(a, ns=(3_000_000_000, 3_000_000_000))
    assert latest_checkpoint(tmp_path) == a


def test_hint_does_not_call_a_broken_prev_good(tmp_path: Path) -> None:
    path = save_checkpoint({"trial": 1}, tmp_path / "c.pt")
    save_checkpoint({"trial": 2}, path)
    prev = previous_path(path)
    prev.write_bytes(prev.read_bytes()[:40])
    path.write_bytes(b"")
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    msg = str(info.value)
    assert "is empty (0 bytes)" in msg
    assert f"the previous checkpoint {prev} cannot be used either (it is truncated" in msg
    assert "previous good checkpoint" not in msg


def test_hint_checks_prev_has_the_required_keys(tmp_path: Path) -> None:
    path = save_checkpoint({"trial": 1}, tmp_path / "c.pt")
    save_checkpoint({"trial": 2, "network": 0}, path)
    with pytest.raises(CheckpointError, match="lacks required keys") as info:
        load_checkpoint(previous_path(path), required_keys=["network"])
    assert "already the kept previous checkpoint" in str(info.value)
    path.write_bytes(b"junk")
    with pytest.raises(CheckpointError, match=r"cannot be used either \(it lacks required keys"):
        load_checkpoint(path, required_keys=["network"])


def test_digest_covers_the_whole_record_and_old_files_still_load(tmp_path: Path) -> None:
    from torchrl_falcon.checkpoint import DIGEST_KEY, content_digest

    path = tmp_path / "c.pt"
    save_checkpoint({"w": torch.arange(4.0), "n": 3}, path)
    raw = torch.load(path, weights_only=True)
    assert raw[DIGEST_KEY] == content_digest({k: v for k, v in raw.items() if k != DIGEST_KEY})
    # an edit of any entry (here the payload, then a marker) with the old digest is refused
    for edit in (lambda r: r["payload"].__setitem__("n", 4), lambda r: r.__setitem__("torch_version", "0")):
        bad = torch.load(path, weights_only=True)
        edit(bad)
        torch.save(bad, tmp_path / "bad.pt")
        with pytest.raises(CheckpointError, match="does not match its digest"):
            load_checkpoint(tmp_path / "bad.pt")
    # format 2 without a digest is refused; format 1 (before digests) loads unverified
    del raw[DIGEST_KEY]
    torch.save(raw, tmp_path / "nodigest.pt")
    with pytest.raises(CheckpointError, match="does not match its digest"):
        load_checkpoint(tmp_path / "nodigest.pt")
    raw["format_version"] = 1
    torch.save(raw, tmp_path / "v1.pt")
    assert load_checkpoint(tmp_path / "v1.pt")["n"] == 3
    # tensors digest by dtype, shape and bytes: equal values of another dtype differ
    assert content_digest(torch.zeros(2)) != content_digest(torch.zeros(2, dtype=torch.float64))
    assert content_digest([1]) != content_digest((1,)) != content_digest([True])
