import pytest
import torch

from osil.config import load_config
from osil.particle import experiment as E
from osil.particle import models as M


def _batch(n, B=4, T=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    demo = {"position": torch.rand(B, T, 2, generator=g) * 2 - 1,
            "velocity": torch.randn(B, T, 2, generator=g) * 0.1,
            "landmarks": (torch.rand(B, 1, n, 2, generator=g) * 2 - 1).expand(B, T, n, 2)}
    obs = {"position": torch.rand(2 * B, 2, generator=g), "velocity": torch.zeros(2 * B, 2),
           "landmarks": torch.rand(2 * B, n, 2, generator=g)}
    return demo, obs, torch.arange(2 * B) // 2


@pytest.mark.parametrize("arch", M.ARCHITECTURES)
@pytest.mark.parametrize("n", [2, 7])
def test_shapes(arch, n):
    torch.manual_seed(0)
    kw = {"plain_lstm": dict(hidden=8), "lstm_attention": dict(hidden=8, attention_dim=16),
          "final_state_attention": dict(attention_dim=16)}[arch]
    model = M.build(arch, n, mlp_hidden=16, **kw)
    demo, obs, index = _batch(n)
    assert model(demo, obs, index).shape == (8, 2)
    if arch != "plain_lstm":
        assert model.last_weights.shape == (4, n)
        torch.testing.assert_close(model.last_weights.sum(-1), torch.ones(4))


def _pad(d, extra):
    d = dict(d)
    lm = d["landmarks"]
    d["landmarks"] = torch.cat([lm, torch.full((*lm.shape[:-2], extra, 2), 0.3)], dim=-2)
    return d


def _small_attention_model(arch):
    torch.manual_seed(0)
    # N is only needed by the plain LSTM: the attention models take any number of landmarks
    return M.build(arch, 2, attention_dim=16, mlp_hidden=16,
                   **({"hidden": 8} if arch == "lstm_attention" else {}))


@pytest.mark.parametrize("arch", ["lstm_attention", "final_state_attention"])
def test_padding_to_more_landmarks_changes_nothing(arch):
    model = _small_attention_model(arch)
    demo, obs, index = _batch(4)
    ref = model(demo, obs, index)
    w_ref = model.last_weights
    pdemo, pobs = _pad(demo, 3), _pad(obs, 3)
    pdemo["mask"] = torch.tensor([[True] * 4 + [False] * 3] * 4)
    out = model(pdemo, pobs, index)
    torch.testing.assert_close(out, ref, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(model.last_weights[:, :4], w_ref, atol=1e-6, rtol=1e-5)
    assert model.last_weights[:, 4:].abs().max() == 0


@pytest.mark.parametrize("arch", ["lstm_attention", "final_state_attention"])
def test_permuting_landmarks_permutes_attention(arch):
    model = _small_attention_model(arch)
    demo, obs, index = _batch(5)
    ref = model(demo, obs, index)
    w = model.last_weights
    perm = torch.tensor([3, 0, 4, 1, 2])
    pdemo = {**demo, "landmarks": demo["landmarks"][..., perm, :]}
    pobs = {**obs, "landmarks": obs["landmarks"][..., perm, :]}
    out = model(pdemo, pobs, index)
    torch.testing.assert_close(model.last_weights, w[:, perm], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)


def test_plain_lstm_is_built_for_one_n():
    model = M.build("plain_lstm", 3, hidden=8, mlp_hidden=8)
    demo, obs, index = _batch(4)
    with pytest.raises(ValueError, match="built for 3 landmarks but got 4"):
        model(demo, obs, index)


def test_unknown_architecture():
    with pytest.raises(ValueError, match="choose one of plain_lstm"):
        M.build("transformer", 3)


def test_demo_frames_keep_the_last():
    assert M.demo_frames(11, 5).tolist() == [0, 5, 10]
    assert M.demo_frames(12, 5).tolist() == [0, 5, 10, 11]


def test_final_state_attention_learns_to_reach(tmp_path):
    """A short real training run reaches most targets at N = 3 (test setting)."""
    cfg = load_config("particle", "ci", landmarks=[3], demos_per_task=40,
                      iterations_final_state_attention=600, batch_tasks=32)
    model, hist = E.train_policy(cfg, "final_state_attention", 3, progress=False)
    assert hist["loss"].iloc[-1] < hist["loss"].iloc[0]
    rate = E.evaluate(model, E.load_datasets(cfg, 3), 3, "test", 60, seed=1)
    assert rate.rate > 0.8, rate
