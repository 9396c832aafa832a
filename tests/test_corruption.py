"""Damaged files are refused with one clear error naming the file, never loaded as wrong values.

Each kind of cached file (demonstration HDF5, torch checkpoint, pickle) is damaged many times at
seeded random offsets across the whole file (a flipped bit, 8 or 64 overwritten bytes), truncated
at several lengths and replaced by garbage. Every trial must either raise the clear error (its
message names the file) or load data identical to the original, compared bit for bit; a raw
h5py/torch/pickle error or a silently different value fails the test. ``pytest -s`` prints the
counts per kind.
"""

import pickle
from collections import OrderedDict

import h5py
import numpy as np
import pandas as pd
import pytest
import torch

from osil.data.hdf5 import (
    CHECKSUM_ATTR,
    SCHEMA_VERSION,
    CorruptDemoFileError,
    DemoFile,
    SchemaError,
    StoredDemo,
    write_demos,
)
from osil.io import (
    CorruptFileError,
    atomic_write_bytes,
    atomic_write_checked,
    load_pickle,
    read_checked,
    save_pickle,
)
from osil.train import Trainer, load_checkpoint, save_checkpoint

# ------------------------------------------------------------------------------ the files


def _demos(rng):
    """A small stacking-like file: obs groups, float32/int16/int32 arrays, an empty stage_ends,
    JSON and scalar attributes."""

    def demo(k, T, stages, blocks):
        return StoredDemo(
            obs={"block_rel": rng.normal(size=(T + 1, blocks, 3)).astype(np.float32),
                 "gripper_state": rng.normal(size=(T + 1, 2)).astype(np.float32)},
            actions=rng.normal(size=(T, 4)).astype(np.float32),
            extras={"stage_ends": np.arange(stages, dtype=np.int32) * 7},
            attrs={"seed": 100 + k, "layout": "ab c", "success": True, "noise_std": 0.1,
                   "attempts": k + 1},
        )

    return {"ab": [demo(k, 24, 1, 2) for k in range(3)],
            "ab_cd": [demo(k, 16, 0 if k == 0 else 2, 4) for k in range(3)]}


def _write_demo_file(path, rng):
    return write_demos(
        path, _demos(rng), family="stacking", env_kwargs={"options": {"camera": "front"}},
        config={"layouts": ["ab", "ab cd"], "noise_std": 0.1, "seed": 0}, config_hash="0123abcd",
        task_attrs={"ab": {"layout": "ab", "stages": 1},
                    "ab_cd": {"layout": "ab cd", "stages": 2}},
    )


def _arrays(d: dict) -> dict:
    return {k: (v.dtype.str, v.shape, v.tobytes()) for k, v in d.items()}


def _snapshot_demo_file(path):
    """Everything a reader can get from the file, in a form compared bit for bit."""
    f = DemoFile(path, family="stacking")
    out = [repr(f.attrs), repr(f.task_attrs), repr(f.env_kwargs), f.tasks,
           [f.num_demos(t) for t in f.tasks], len(f)]
    for task, demos in f.load_all().items():
        for d in demos:
            out.append((task, repr(d.attrs), _arrays(d.obs), _arrays({"a": d.actions}),
                        _arrays(d.extras)))
    part = f.load("ab_cd", 1, obs_keys=["gripper_state"], extras=["stage_ends"])
    out.append((_arrays(part.obs), _arrays(part.extras), repr(part.attrs)))
    return out


def _tiny_trainer(path):
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2))

    def batch_fn(rng):
        return torch.as_tensor(rng.normal(size=(8, 4)), dtype=torch.float32)

    def loss_fn(m, x):
        return (m(x) ** 2).mean()

    return Trainer(model, batch_fn, loss_fn, seed=0, meta={"architecture": "mlp"},
                   checkpoint_path=path, iterations_per_epoch=3, checkpoint_every=1,
                   device="cpu", ema_decay=0.5)


def _canon(obj):
    """A bit-for-bit comparable form of a checkpoint payload (tensors, arrays, containers)."""
    if isinstance(obj, torch.Tensor):
        return ("tensor", str(obj.dtype), tuple(obj.shape), obj.detach().cpu().numpy().tobytes())
    if isinstance(obj, np.ndarray):
        return ("array", obj.dtype.str, obj.shape, obj.tobytes())
    if isinstance(obj, dict):
        return ("dict", [(repr(k), _canon(v)) for k, v in obj.items()])
    if isinstance(obj, (list, tuple)):
        return (type(obj).__name__, [_canon(v) for v in obj])
    return ("value", type(obj).__name__, repr(obj))


def _pickled_object():
    rng = np.random.default_rng(7)
    df = pd.DataFrame({"stages": [1, 1, 2], "success": [True, False, True],
                       "outcome": ["success", "wrong move", "success"],
                       "reward": rng.normal(size=3)})
    return {"df": df, "weights": rng.normal(size=(5, 3)).astype(np.float32),
            "rows": [{"epoch": 1, "loss": 0.5}], "name": "final_state"}


def _snapshot_pickle(path):
    obj = load_pickle(path)
    return (pickle.dumps(obj["df"]), _canon({k: v for k, v in obj.items() if k != "df"}))


# ------------------------------------------------------------------------------ the trials


def _damaged(original: bytes, rng, trial: int) -> tuple[bytes, str]:
    """``original`` with a flipped bit, 8 or 64 random bytes at a random offset (uniform over
    the whole file)."""
    data = bytearray(original)
    offset = int(rng.integers(0, len(data)))
    mode = trial % 3
    if mode == 0:
        data[offset] ^= 1 << int(rng.integers(0, 8))
        return bytes(data), f"bit flip at {offset}"
    n = 8 if mode == 1 else 64
    end = min(offset + n, len(data))
    data[offset:end] = rng.integers(0, 256, size=end - offset, dtype=np.uint8).tobytes()
    return bytes(data), f"{n} random bytes at {offset}"


def _variants(original: bytes, rng, trials: int):
    for trial in range(trials):
        yield _damaged(original, rng, trial)
    for length in sorted({0, 1, 7, 8, 47, 48, 49, 100, len(original) // 2, len(original) - 1}):
        yield original[:length], f"truncated to {length} bytes"
    yield rng.integers(0, 256, size=len(original), dtype=np.uint8).tobytes(), "garbage"
    yield original + b"\0" * 16, "16 bytes appended"


def _run_trials(kind, original_path, snapshot, clear_error, rng, trials):
    """Damage a copy of ``original_path`` in every way of :func:`_variants`; returns counts."""
    original = original_path.read_bytes()
    reference = snapshot(original_path)
    damaged_path = original_path.with_name("damaged_" + original_path.name)
    counts = {"trials": 0, "clear errors": 0, "identical loads": 0, "silent wrong": 0}
    failures = []
    for data, how in _variants(original, rng, trials):
        damaged_path.write_bytes(data)
        counts["trials"] += 1
        try:
            got = snapshot(damaged_path)
        except clear_error as exc:
            if str(damaged_path) not in str(exc) or "delete it" not in str(exc):
                failures.append(f"{how}: error without the file or the fix: {exc}")
            counts["clear errors"] += 1
            continue
        except Exception as exc:  # a raw library error: not the clear one
            failures.append(f"{how}: raw {type(exc).__name__}: {exc}")
            continue
        if got == reference:
            counts["identical loads"] += 1
        else:
            counts["silent wrong"] += 1
            failures.append(f"{how}: loaded values that differ from the original")
    print(f"\n{kind}: " + ", ".join(f"{v} {k}" for k, v in counts.items()))
    assert not failures, "\n".join(failures[:20])
    assert counts["silent wrong"] == 0 and counts["clear errors"] > trials // 2
    return counts


def test_damaged_demonstration_files_are_refused(tmp_path):
    rng = np.random.default_rng(2024)
    path = _write_demo_file(tmp_path / "train.h5", rng)
    # SchemaError: a damaged schema_version gets the schema message, which also names the file
    # and says to delete it; every other damage is a CorruptDemoFileError (a SchemaError)
    _run_trials("demonstration HDF5", path, _snapshot_demo_file, SchemaError, rng, trials=180)


def test_damaged_checkpoints_are_refused(tmp_path):
    from osil.config import load_config
    from osil.particle import experiment as E

    cfg = load_config("particle", "ci", landmarks=[2])
    E.train_policy(cfg, "final_state_attention", 2, progress=False)
    path = tmp_path / "policy.pt"
    path.write_bytes(E.checkpoint_path(cfg, "final_state_attention", 2).read_bytes())
    snapshot = lambda p: _canon(load_checkpoint(p))  # noqa: E731
    _run_trials("particle checkpoint", path, snapshot, CorruptFileError,
                np.random.default_rng(2025), trials=120)


def test_damaged_trainer_checkpoints_are_refused(tmp_path):
    trainer = _tiny_trainer(tmp_path / "ck.pt")
    trainer.fit(6, progress=False)  # model, Adamax state, generators, history, EMA
    snapshot = lambda p: _canon(load_checkpoint(p, {"architecture": "mlp"}))  # noqa: E731
    _run_trials("trainer checkpoint", tmp_path / "ck.pt", snapshot, CorruptFileError,
                np.random.default_rng(2027), trials=60)


def test_damaged_pickles_are_refused(tmp_path):
    save_pickle(tmp_path / "results.pkl", _pickled_object())
    _run_trials("pickle", tmp_path / "results.pkl", _snapshot_pickle, CorruptFileError,
                np.random.default_rng(2026), trials=120)


# ------------------------------------------------------------------- specific refusals


def test_checked_file_round_trip_and_its_errors(tmp_path):
    path = tmp_path / "x.bin"
    atomic_write_checked(path, b"hello world")
    assert read_checked(path) == b"hello world"
    assert path.read_bytes()[:8] == b"OSILCHK1" and len(path.read_bytes()) == 48 + 11
    whole = path.read_bytes()
    path.write_bytes(whole[:-1])
    with pytest.raises(CorruptFileError, match=r"is truncated \(10 bytes of data, its header "
                                               r"says 11\)"):
        read_checked(path)
    path.write_bytes(whole[:20])
    with pytest.raises(CorruptFileError, match=r"is truncated \(20 bytes, not even a header"):
        read_checked(path)
    atomic_write_checked(path, b"")
    assert read_checked(path) == b""
    atomic_write_bytes(path, b"plain old bytes, no header")
    with pytest.raises(CorruptFileError, match=r"x\.bin has no osil checksum header.*delete it; "
                                               r"it will be rebuilt"):
        read_checked(path)
    with pytest.raises(FileNotFoundError):
        read_checked(tmp_path / "none.bin")
    err = CorruptFileError(path, "is odd")
    assert isinstance(err, ValueError) and err.path == path
    assert str(err) == f"{path} is odd: delete it; it will be rebuilt"
    demo_err = CorruptDemoFileError(path, "is odd")
    assert str(demo_err) == f"{path} is odd: delete it; it will be collected again"
    for e in (err, demo_err):  # errors raised in pool workers keep their message
        back = pickle.loads(pickle.dumps(e))
        assert type(back) is type(e) and str(back) == str(e) and back.path == path


def test_a_damaged_length_field_is_called_a_damaged_header(tmp_path):
    """A flipped high byte of the header's length says "damaged header", not "truncated with
    a header that says 8528496946260806429"; a real truncation still says truncated."""
    import struct

    from osil.io import CHECKED_MAGIC

    path = tmp_path / "x.bin"
    atomic_write_checked(path, b"0123456789" * 10)
    raw = bytearray(path.read_bytes())
    length_at = len(CHECKED_MAGIC)
    raw[length_at + 7] ^= 0x76  # the length's top byte: ~8.5e18 bytes
    path.write_bytes(bytes(raw))
    with pytest.raises(CorruptFileError, match=r"has a damaged header \(its length field is "
                                               r"unreadable; the file holds 100 bytes") as e:
        read_checked(path)
    assert str(struct.unpack_from("<Q", raw, length_at)[0]) not in str(e.value)
    atomic_write_checked(path, b"0123456789" * 10)
    path.write_bytes(path.read_bytes()[:-5])
    with pytest.raises(CorruptFileError, match=r"is truncated \(95 bytes of data, its header "
                                               r"says 100\)"):
        read_checked(path)


def test_old_format_checkpoint_and_pickle_are_refused(tmp_path):
    torch.save({"model": {}, "meta": {}}, tmp_path / "old.pt")  # the format before checksums
    with pytest.raises(CorruptFileError, match=r"old\.pt has no osil checksum header"):
        load_checkpoint(tmp_path / "old.pt")
    (tmp_path / "old.pkl").write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(CorruptFileError, match=r"old\.pkl has no osil checksum header"):
        load_pickle(tmp_path / "old.pkl")
    # intact bytes that this code cannot rebuild (a class that no longer exists) are stale
    atomic_write_checked(tmp_path / "stale.pkl",
                         pickle.dumps(OrderedDict(a=1)).replace(b"OrderedDict", b"OrderedDixt"))
    with pytest.raises(CorruptFileError, match=r"stale\.pkl cannot be unpickled"):
        load_pickle(tmp_path / "stale.pkl")
    save_checkpoint(tmp_path / "new.pt", {"meta": {"architecture": "x"}, "w": torch.ones(2)})
    assert load_checkpoint(tmp_path / "new.pt", {"architecture": "x"})["w"].tolist() == [1, 1]


def _set_attr(where, key, value):
    def edit(h):
        h[where].attrs[key] = value
    return edit


def _replace_array(where, value):
    def edit(h):
        if where in h:
            del h[where]
        h[where] = value
    return edit


def _swap_demos(h):
    h.move("data/ab/demo_0", "data/ab/tmp")
    h.move("data/ab/demo_1", "data/ab/demo_0")
    h.move("data/ab/tmp", "data/ab/demo_1")


def test_changed_attributes_and_values_are_refused(tmp_path):
    """Edits through h5py (valid HDF5, so only the checksums can tell): all refused."""
    rng = np.random.default_rng(0)
    edits = {
        "config": _set_attr("/", "config", '{"noise_std": 0.2}'),
        "config_hash": _set_attr("/", "config_hash", "ffffffff"),
        "env_kwargs": _set_attr("/", "env_kwargs", '{"options": {}}'),
        "family": _set_attr("/", "family", "stacking "),
        "task layout": _set_attr("data/ab_cd", "layout", "ab dc"),
        "demo seed": _set_attr("data/ab/demo_1", "seed", 7),
        "demo seed type": _set_attr("data/ab/demo_1", "seed", 101.0),
        "new attribute": _set_attr("data/ab/demo_1", "extra", 1),
        "checksum removed": lambda h: h["data/ab"].attrs.__delitem__(CHECKSUM_ATTR),
        "value": _replace_array("data/ab/demo_0/actions",
                                np.full((24, 4), 1e30, np.float32)),
        "dtype": _replace_array("data/ab/demo_0/stage_ends", np.zeros((1,), np.int64)),
        "empty stage_ends filled": _replace_array("data/ab_cd/demo_0/stage_ends",
                                                  np.array([3], np.int32)),
        "added array": _replace_array("data/ab/demo_0/actions_clean", np.zeros((24, 4))),
        "removed demo": lambda h: h.__delitem__("data/ab/demo_2"),
        "renamed obs": lambda h: h.move("data/ab/demo_0/obs/block_rel",
                                        "data/ab/demo_0/obs/block_rex"),
        "swapped demos": _swap_demos,
    }
    for name, edit in edits.items():
        path = _write_demo_file(tmp_path / f"{name.replace(' ', '_')}.h5", rng)
        with h5py.File(path, "a") as h:
            edit(h)
        with pytest.raises(CorruptDemoFileError, match=rf"{path.name} is corrupt.*delete it; "
                                                       r"it will be collected again") as exc:
            _snapshot_demo_file(path)
        assert isinstance(exc.value, SchemaError) and isinstance(exc.value, CorruptFileError)


def test_non_hdf5_file_and_file_without_checksums(tmp_path):
    (tmp_path / "junk.h5").write_bytes(b"not an hdf5 file at all" * 10)
    with pytest.raises(CorruptDemoFileError, match=r"junk\.h5 is not a readable HDF5 file"):
        DemoFile(tmp_path / "junk.h5")
    # the current schema version without checksums (written by hand): refused, not trusted
    with h5py.File(tmp_path / "bare.h5", "w") as h:
        h.attrs["schema_version"] = SCHEMA_VERSION
        h.create_group("data")
    with pytest.raises(CorruptDemoFileError, match="no checksum attribute"):
        DemoFile(tmp_path / "bare.h5")


def test_arrays_of_every_stored_dtype_round_trip(tmp_path):
    arrays = {"f4": np.arange(6, dtype=np.float32).reshape(3, 2),
              "f8": np.array([np.nan, -0.0, np.inf]), "i2": np.array([-3, 4], np.int16),
              "u1": np.zeros(0, np.uint8), "b": np.array([True, False]),
              "be": np.arange(3, dtype=">f4"), "s": np.array([b"ab", b"c"]),
              "scalar": np.float32(2.5), "empty2d": np.zeros((0, 4), np.float32)}
    demo = StoredDemo(obs={"x": np.zeros((3, 1), np.float32)}, actions=np.zeros((2, 1), np.float32),
                extras=arrays, attrs={"flag": False, "none": None, "list": [1, 2.5, "a"]})
    path = write_demos(tmp_path / "d.h5", {"t": [demo]}, family="toy", env_kwargs={})
    back = DemoFile(path).load("t", 0)
    for key, value in arrays.items():
        got = np.asarray(back.extras[key])
        assert got.shape == np.shape(value) and got.tobytes() == np.asarray(value).tobytes()
    assert back.attrs["flag"] is False and back.attrs["none"] is None
    assert back.attrs["list"] == [1, 2.5, "a"]
