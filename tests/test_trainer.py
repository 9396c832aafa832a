import numpy as np
import pytest
import torch

from osil.config import load_config
from osil.io import CorruptFileError
from osil.particle import experiment as E
from osil.train import CheckpointError, Trainer, load_checkpoint


def _setup(tmp_path, path_name="ck.pt", ema_decay=0.0):
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1)
    w = torch.tensor([[1.0, -2.0, 0.5]])

    def batch_fn(rng):
        x = torch.as_tensor(rng.normal(size=(16, 3)), dtype=torch.float32)
        return x, x @ w.T

    def loss_fn(m, b):
        return ((m(b[0]) - b[1]) ** 2).mean()

    return Trainer(model, batch_fn, loss_fn, seed=3, meta={"architecture": "linear"},
                   checkpoint_path=tmp_path / path_name, iterations_per_epoch=10,
                   checkpoint_every=1, device="cpu", lr=0.05, ema_decay=ema_decay)


def test_loss_goes_down_and_history(tmp_path):
    t = _setup(tmp_path)
    hist = t.fit(200, progress=False)
    assert len(hist) == 20 and hist["loss"].iloc[-1] < 0.1 * hist["loss"].iloc[0]
    assert list(hist["iteration"]) == list(range(10, 201, 10))


def test_resume_continues_exactly(tmp_path):
    straight = _setup(tmp_path, "a.pt")
    straight.fit(60, progress=False)
    next_loss = straight.step()

    first = _setup(tmp_path, "b.pt")
    first.fit(30, progress=False)  # "killed" here: the checkpoint at 30 is on disk
    resumed = _setup(tmp_path, "b.pt")
    assert resumed.iteration == 30
    resumed.fit(60, progress=False)
    assert resumed.step() == pytest.approx(next_loss, rel=1e-6)
    assert resumed.history["loss"].tolist() == pytest.approx(straight.history["loss"].tolist())


def test_weight_average_follows_its_formula_and_resumes_exactly(tmp_path):
    off = _setup(tmp_path, "off.pt")
    assert off.eval_model is off.model
    t = _setup(tmp_path, "a.pt", ema_decay=0.9)
    expect = {k: v.clone() for k, v in t.model.state_dict().items()}
    for _ in range(5):
        t.step()
        for k, v in t.model.state_dict().items():
            expect[k] = 0.9 * expect[k] + 0.1 * v
    for k, v in t.eval_model.state_dict().items():
        torch.testing.assert_close(v, expect[k])
    assert not torch.allclose(t.eval_model.weight, t.model.weight)
    assert not t.eval_model.weight.requires_grad

    straight = _setup(tmp_path, "b.pt", ema_decay=0.9)
    straight.fit(40, progress=False)
    first = _setup(tmp_path, "c.pt", ema_decay=0.9)
    first.fit(20, progress=False)  # "killed" at 20
    resumed = _setup(tmp_path, "c.pt", ema_decay=0.9)
    resumed.fit(40, progress=False)
    for a, b in zip(resumed.eval_model.parameters(), straight.eval_model.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    # the training trajectory does not depend on the average
    plain = _setup(tmp_path, "d.pt")
    plain.fit(40, progress=False)
    torch.testing.assert_close(plain.model.weight, straight.model.weight, rtol=0, atol=0)


def test_checkpoint_of_another_architecture_is_refused(tmp_path):
    t = _setup(tmp_path)
    t.fit(10, progress=False)
    with pytest.raises(CheckpointError, match="architecture='linear'.*architecture='lstm'"):
        load_checkpoint(tmp_path / "ck.pt", {"architecture": "lstm"})


def test_missing_checkpoint_says_what_to_do(tmp_path):
    with pytest.raises(FileNotFoundError, match="train the policy first"):
        load_checkpoint(tmp_path / "none.pt")


def test_damaged_checkpoint_is_refused_not_loaded(tmp_path):
    t = _setup(tmp_path)
    t.fit(10, progress=False)
    path = tmp_path / "ck.pt"
    path.write_bytes(path.read_bytes()[:-10])
    with pytest.raises(CorruptFileError, match=r"ck\.pt is truncated.*delete it; it will be "
                                               "rebuilt"):
        _setup(tmp_path)


def test_particle_policy_checkpoint_round_trip(tmp_path, monkeypatch):
    cfg = load_config("particle", "ci", landmarks=[2])
    model, _ = E.train_policy(cfg, "final_state_attention", 2, progress=False)
    path = E.checkpoint_path(cfg, "final_state_attention", 2)
    back = E.load_policy(path, "final_state_attention", 2, cfg)
    for a, b in zip(model.state_dict().values(), back.state_dict().values()):
        torch.testing.assert_close(a, b)
    with pytest.raises(CheckpointError, match="architecture"):
        E.load_policy(path, "lstm_attention", 2, cfg)
    # finished policies are loaded, not retrained: no step runs, the checkpoint is not rewritten
    before = path.stat()
    monkeypatch.setattr(Trainer, "step", lambda self: pytest.fail("a finished policy retrained"))
    again, hist = E.train_policy(cfg, "final_state_attention", 2, progress=False)
    after = path.stat()
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)
    assert len(hist) == cfg.iterations_final_state_attention // cfg.iterations_per_epoch
    np.testing.assert_allclose(again.context.weight.detach(), model.context.weight.detach())
