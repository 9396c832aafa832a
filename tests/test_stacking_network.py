"""Tests of the block-stacking policy network (osil/stacking/network.py) and weight norm."""

from __future__ import annotations

import math

import pytest
import torch

from osil.nn.weightnorm import WNConv1d, WNLinear, data_dependent_init, weightnorm_layers
from osil.stacking.learning.network import (
    DemoBatch,
    DemoEmbedding,
    Observation,
    StackingNetConfig,
    StackingPolicyNet,
    downsample,
    final_state,
    select_frames,
    snapshot,
    temporal_dropout_frames,
)

SMALL = {"D": 16, "heads": 2, "nbr_heads": 2, "hidden": (32, 32)}


def make_net(seed: int = 0, **kw) -> StackingPolicyNet:
    with torch.random.fork_rng():
        torch.manual_seed(seed)  # parameter init draws from the global RNG
        return StackingPolicyNet(StackingNetConfig(**{**SMALL, **kw}))


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def make_demo(lengths, nblocks, T=None, N=None, seed=0, fill=0.0) -> DemoBatch:
    """Random demonstrations with the given lengths / block counts, padded to (T, N) with
    ``fill`` (NaN-free garbage when nonzero) in the padded entries."""
    g = gen(seed)
    T = T or max(lengths)
    N = N or max(nblocks)
    B = len(lengths)
    blocks = torch.full((B, T, N, 3), fill)
    robot = torch.full((B, T, 2), fill)
    for b, (L, n) in enumerate(zip(lengths, nblocks, strict=True)):
        blocks[b, :L, :n] = torch.randn(L, n, 3, generator=g)
        robot[b, :L] = torch.randn(L, 2, generator=g)
    mask = torch.arange(T)[None] < torch.tensor(lengths)[:, None]
    block_mask = torch.arange(N)[None] < torch.tensor(nblocks)[:, None]
    return DemoBatch(blocks, robot, mask, block_mask)


def make_obs(demo_index, nblocks, N=None, seed=1, fill=0.0) -> Observation:
    g = gen(seed)
    N = N or max(nblocks)
    blocks = torch.full((len(demo_index), N, 3), fill)
    for i, d in enumerate(demo_index):
        n = nblocks[d]
        blocks[i, :n] = torch.randn(n, 3, generator=g)
    robot = torch.randn(len(demo_index), 2, generator=g)
    return Observation(blocks, robot)


def pad_demo(demo: DemoBatch, T: int, N: int, fill: float) -> DemoBatch:
    B, T0, N0, _ = demo.blocks.shape
    blocks = torch.full((B, T, N, 3), fill)
    robot = torch.full((B, T, 2), fill)
    blocks[:, :T0, :N0] = demo.blocks
    robot[:, :T0] = demo.robot
    mask = torch.zeros(B, T, dtype=torch.bool)
    mask[:, :T0] = demo.mask
    block_mask = torch.zeros(B, N, dtype=torch.bool)
    block_mask[:, :N0] = demo.block_mask
    blocks[~mask] = fill  # garbage everywhere outside the real steps and blocks
    robot[~mask] = fill
    blocks.masked_fill_(~block_mask[:, None, :, None], fill)
    return DemoBatch(blocks, robot, mask, block_mask)


def pad_obs(obs: Observation, N: int, fill: float) -> Observation:
    B, N0, _ = obs.blocks.shape
    blocks = torch.full((B, N, 3), fill)
    blocks[:, :N0] = obs.blocks
    return Observation(blocks, obs.robot.clone())


LENGTHS, NBLOCKS = [60, 23, 41], [5, 2, 3]
DEMO_INDEX = torch.tensor([0, 0, 1, 2, 2, 1, 0])


# ------------------------------------------------------------------------------ frame selection


def test_temporal_dropout_frames_counts_order_and_reproducibility():
    mask = torch.arange(1000)[None] < torch.tensor([1000, 400, 7, 1])[:, None]
    frames, fmask = temporal_dropout_frames(mask, 0.95, gen(3), copies=2)
    assert frames.shape == (8, 50) and fmask.shape == (8, 50)
    assert fmask.sum(1).tolist() == [50, 20, 1, 1] * 2  # ceil(L * 0.05), >= 1
    lengths = mask.sum(1).repeat(2)
    for r in range(8):
        f = frames[r, fmask[r]]
        assert bool((f[1:] > f[:-1]).all()) and int(f.max()) < int(lengths[r])
    assert not torch.equal(frames[0], frames[4])  # copies are independent draws
    frames2, _ = temporal_dropout_frames(mask, 0.95, gen(3), copies=2)
    assert torch.equal(frames, frames2)  # same generator seed, same frames
    # the kept frames are spread over the whole demonstration (uniform, not a prefix)
    big, _ = temporal_dropout_frames(torch.ones(200, 1000, dtype=torch.bool), 0.95, gen(4))
    assert abs(big.float().mean().item() - 499.5) < 15


def test_downsample_gathers_the_selected_frames():
    demo = make_demo([30, 12], [3, 2], seed=5)
    out = downsample(demo, 0.8, gen(0), copies=3)
    frames, fmask = temporal_dropout_frames(demo.mask, 0.8, gen(0), copies=3)
    assert out.blocks.shape == (6, 6, 3, 3) and out.mask.sum(1).tolist() == [6, 3] * 3
    for r in range(6):
        b = r % 2
        f = frames[r, fmask[r]]
        assert torch.equal(out.blocks[r, : len(f)], demo.blocks[b, f])
        assert torch.equal(out.robot[r, : len(f)], demo.robot[b, f])
        assert torch.equal(out.block_mask[r], demo.block_mask[b])


def test_final_state_and_snapshot_frame_selection():
    T, N = 9, 2
    t = torch.arange(T, dtype=torch.float)
    blocks = t[None, :, None, None].expand(2, T, N, 3).clone()  # value = time index
    blocks[1] += 100
    robot = t[None, :, None].expand(2, T, 2).clone()
    demo = DemoBatch(blocks, robot, torch.arange(T)[None] < torch.tensor([9, 5])[:, None])
    fs = final_state(demo)
    assert fs.blocks.shape == (2, 1, N, 3) and bool(fs.mask.all())
    assert fs.blocks[:, 0, 0, 0].tolist() == [8.0, 104.0]  # last real frame of each
    sn = snapshot(demo, [[2, 5, 8], [1, 4]])
    assert sn.mask.tolist() == [[True, True, True], [True, True, False]]
    assert sn.blocks[0, :, 0, 0].tolist() == [2.0, 5.0, 8.0]
    assert sn.blocks[1, :2, 0, 0].tolist() == [101.0, 104.0]
    assert sn.robot[1, :2, 0].tolist() == [1.0, 4.0]
    padded = snapshot(demo, torch.tensor([[2, 5, 8], [1, 4, -1]]))
    assert torch.equal(padded.blocks[padded.mask], sn.blocks[sn.mask])
    with pytest.raises(ValueError):
        snapshot(demo, [[2], [7]])  # step 7 of demo 1 is padding
    with pytest.raises(ValueError):
        select_frames(demo, torch.tensor([[0], [6]]))


def test_conditioning_variants_embed_the_selected_frames():
    demo = make_demo([20, 11], [3, 2], seed=2)
    stage_ends = [[6, 13, 19], [10]]
    for cond, expect in [
        ("final_state", final_state(demo)),
        ("snapshot", snapshot(demo, stage_ends)),
    ]:
        net = make_net(conditioning=cond).eval()
        emb = net.embed_demo(demo, stage_ends=stage_ends, copies=5)
        ref = net.embed_demo(expect, select=False)
        assert emb.copies == 1 and torch.equal(emb.time_mask, expect.mask)
        torch.testing.assert_close(emb.h, ref.h)
    net = make_net(conditioning="snapshot")
    with pytest.raises(ValueError):
        net.embed_demo(demo)


# ------------------------------------------------------------------------------ shapes


def test_module_shapes_mixed_lengths_and_block_counts():
    net = make_net(D=64, hidden=(256, 256)).train()
    demo = make_demo(LENGTHS, NBLOCKS)
    obs = make_obs(DEMO_INDEX.tolist(), NBLOCKS)
    emb = net.embed_demo(demo, generator=gen(0))
    Tk = [math.ceil(L * 0.05) for L in LENGTHS]  # 3, 2, 3
    assert emb.h.shape == (3, max(Tk), 5, 64) and emb.time_mask.sum(1).tolist() == Tk
    out = net(emb, obs, DEMO_INDEX)
    assert out.shape == (7, 4, max(net.config.bins))
    assert bool((out[:, 3, 2:] == -1e9).all())  # the grip dimension has 2 bins
    maps = net.attention_maps()
    H = 2
    assert maps["neighbourhood/0"].shape == (3, max(Tk), 5, 2, 5)
    assert maps["temporal/3"].shape == (7, H, max(Tk))
    assert maps["spatial/0"].shape == (7, 5, H, 5)
    assert maps["final"].shape == (7, 2, H, 5)
    # weights live only on real steps / blocks and are normalised
    tw = maps["temporal/0"]
    torch.testing.assert_close(tw.sum(-1), torch.ones(7, H))
    assert bool((tw[DEMO_INDEX == 1][..., 2:] == 0).all())  # demo 1 has 2 kept steps
    sw, fw = maps["spatial/1"], maps["final"]
    assert bool((sw[DEMO_INDEX == 2][..., 3:] == 0).all())  # demo 2 has 3 blocks
    assert bool((fw[DEMO_INDEX == 1][..., 2:] == 0).all())
    assert len(list(net.context_net.cells)) == 4  # untied LSTM cells
    assert net.config.context_dim == 2 + 6 * H
    ens = net.embed_demo(demo, generator=gen(0), copies=10)
    assert ens.h.shape[0] == 30 and ens.num_demos == 3
    assert net.act(ens, obs, DEMO_INDEX).shape == (7, 4)
    cont = make_net(D=64, action_head="continuous")
    assert cont(demo, obs, DEMO_INDEX, generator=gen(0)).shape == (7, 4)


def test_demo_index_equals_repeating_the_demonstrations():
    net = make_net().eval()
    demo = make_demo(LENGTHS, NBLOCKS)
    obs = make_obs(DEMO_INDEX.tolist(), NBLOCKS)
    emb = net.embed_demo(demo, generator=gen(1))
    shared = net(emb, obs, DEMO_INDEX)
    rep = DemoEmbedding(emb.h[DEMO_INDEX], emb.time_mask[DEMO_INDEX], emb.block_mask[DEMO_INDEX])
    torch.testing.assert_close(net(rep, obs), shared, atol=1e-5, rtol=0)


# ------------------------------------------------------------------------------ fused vs reference


def _loss_and_grads(net, demo, obs, index, target):
    net.zero_grad(set_to_none=True)
    loss = net.loss(net(demo, obs, index, generator=gen(4)), target)
    loss.backward()
    grads = {n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None}
    return float(loss.detach()), grads, net.attention_maps()


@pytest.mark.parametrize("head,separate", [("discrete", False), ("continuous", False),
                                           ("discrete", True)])
@pytest.mark.parametrize("index", [[0, 0, 1, 1, 2, 2], [0, 1, 0, 2, 1, 2], DEMO_INDEX.tolist()])
def test_fused_network_equals_the_reference_implementation(head, separate, index, monkeypatch):
    """The fused hot path (osil.nn.scoring's scoring and short-axis softmax, two layers on one
    input as one product, observations grouped per demonstration, step 0's read once per row,
    the one-sigmoid LSTM gates, the demonstration network on the real steps only) computes the
    reference implementation's loss, gradients and attention maps (the neighbourhood maps at
    the real steps' real blocks: elsewhere neither is read), for grouped observations (2 per
    demonstration), for 2 per demonstration in another order, and for an arbitrary demo_index;
    with one query per head too (the paired products then split H*D and D outputs)."""
    from osil.nn import scoring
    from osil.stacking.learning.network import reference_implementation

    monkeypatch.setattr(scoring, "_FUSED_MIN_ELEMENTS", 0)  # the fused node even at this size
    net = make_net(action_head=head, separate_head_queries=separate).train()
    demo = make_demo(LENGTHS, NBLOCKS, seed=12)
    index = torch.tensor(index)
    obs = make_obs(index.tolist(), NBLOCKS, seed=13)
    target = torch.rand(len(index), 4, generator=gen(14)) * 2 - 1
    data_dependent_init(net, demo, obs, index, generator=gen(4))
    loss, grads, maps = _loss_and_grads(net, demo, obs, index, target)
    with reference_implementation():
        ref_loss, ref_grads, ref_maps = _loss_and_grads(net, demo, obs, index, target)
    assert abs(loss - ref_loss) <= 1e-6 * abs(ref_loss)
    assert grads.keys() == ref_grads.keys()
    for name, g in ref_grads.items():  # float32 rounding, relative to each gradient's size
        assert float((grads[name] - g).norm()) <= 5e-5 * float(g.norm()) + 1e-9, name
    assert maps.keys() == ref_maps.keys()
    shown = net.prepare_demo(demo, gen(4))  # the frames the passes embedded
    real = shown.mask[:, :, None] & shown.block_mask[:, None, :]  # (B, T', N) real queries
    for name, m in ref_maps.items():
        if name.startswith("neighbourhood/"):  # the fused one is zero at padded steps
            torch.testing.assert_close(maps[name][real], m[real], rtol=0, atol=1e-6, msg=name)
            assert bool((maps[name][~shown.mask] == 0).all()), name
        else:
            torch.testing.assert_close(maps[name], m, rtol=0, atol=1e-6, msg=name)


@pytest.mark.parametrize("kernel,dilation,padding", [(2, 1, "causal"), (2, 3, "causal"),
                                                     (2, 3, "same"), (3, 2, "same"),
                                                     (1, 1, "causal")])
def test_the_packed_convolution_is_the_padded_one_at_the_real_steps(kernel, dilation, padding):
    """``WNConv1d.forward_packed`` on the real steps packed into one axis (taps reading their
    steps through ``_pack_steps``) gives the padded convolution's values and gradients at the
    real steps, also for a mask with holes (a hole reads zero, as padding does)."""
    from osil.stacking.learning.network import _pack_steps

    conv = WNConv1d(5, 4, kernel, dilation=dilation, padding=padding)
    B, T, N = 3, 9, 2
    x = torch.randn(B, T, N, 5, generator=gen(20), requires_grad=True)
    mask = torch.arange(T)[None] < torch.tensor([9, 4, 6])[:, None]  # (B, T)
    mask[0, 2] = mask[0, 5] = False  # holes
    index, sources = _pack_steps(mask, set(conv.tap_offsets()))
    assert index.tolist() == mask.reshape(-1).nonzero().squeeze(1).tolist()
    xp = x.reshape(B * T, N, 5)[index].detach().requires_grad_(True)  # (P, N, 5)
    got = conv.forward_packed(xp, [sources.get(o) for o in conv.tap_offsets()])  # (P, N, 4)
    want = conv(x, mask=mask[:, :, None].expand(B, T, N), time_axis=1)  # (B, T, N, 4)
    want = want.reshape(B * T, N, 4)[index]
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)
    up = torch.randn(got.shape, generator=gen(21))
    g_got = torch.autograd.grad((got * up).sum(), (xp, conv.v, conv.g, conv.bias))
    g_want = torch.autograd.grad((want * up).sum(), (x, conv.v, conv.g, conv.bias))
    torch.testing.assert_close(g_got[0], g_want[0].reshape(B * T, N, 5)[index], rtol=1e-5,
                               atol=1e-6)
    for a, b in zip(g_got[1:], g_want[1:], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    conv.ddi_pending = True
    with pytest.raises(RuntimeError, match="data-dependent init"):
        conv.forward_packed(xp, [sources.get(o) for o in conv.tap_offsets()])


@pytest.mark.parametrize("padding", ["causal", "same"])
def test_the_demonstration_network_computes_on_the_real_steps_only(padding, monkeypatch):
    """A batch with padded steps goes through the packed path (``_packs``), whose embedding,
    weights and gradients are the padded computation's at every real step (padded blocks
    included, which the context network reads), and zero at padded steps; a batch without
    padded steps, the data-dependent init and a forward hook take the padded path."""
    from osil.stacking.learning import network

    net = make_net(conv_padding=padding, dropout_p=0.8).train()
    demo = net.prepare_demo(make_demo([60, 23, 41], [4, 2, 3], seed=22), gen(23))
    assert demo.mask.sum(1).tolist() == [12, 5, 9]  # every dilation (up to 8) reads a step
    dn = net.demo_net
    assert dn._packs(demo)

    def run():
        dn.zero_grad(set_to_none=True)
        h, ws = dn(demo)  # (B, T, N, D), [(B, T, N, H, N)]
        up = torch.randn(h.shape, generator=gen(24)) * demo.mask[:, :, None, None]  # as read
        (h * up).sum().backward()
        return h.detach(), ws, {n: p.grad.clone() for n, p in dn.named_parameters()}

    h, ws, grads = run()
    monkeypatch.setattr(network.DemonstrationNetwork, "_packs", lambda self, d: False)
    h0, ws0, grads0 = run()
    monkeypatch.undo()
    real, pad = demo.mask, ~demo.mask  # (B, T)
    torch.testing.assert_close(h[real], h0[real], rtol=1e-5, atol=1e-5)
    assert bool((h[pad] == 0).all())
    for w, w0 in zip(ws, ws0, strict=True):
        torch.testing.assert_close(w[real], w0[real], rtol=0, atol=1e-6)
        assert bool((w[pad] == 0).all())
    for n, g0 in grads0.items():
        assert float((grads[n] - g0).norm()) <= 1e-5 * float(g0.norm()) + 1e-9, n
    full = DemoBatch(demo.blocks[:1, :3], demo.robot[:1, :3], demo.mask[:1, :3],
                     demo.block_mask[:1])
    assert bool(full.mask.all()) and not dn._packs(full)
    handle = dn.proj.register_forward_hook(lambda *a: None)
    assert not dn._packs(demo)
    handle.remove()
    dn.proj.ddi_pending = True
    assert not dn._packs(demo)
    dn.proj.ddi_pending = False
    with network.reference_implementation():
        assert not dn._packs(demo)


def test_two_layers_on_one_input_are_their_own_calls_and_keep_their_hooks():
    """``_two_linears`` gives each layer's own output and gradient (one query per head: H*D
    and D outputs); a layer with a forward hook is called as itself, so the hook runs."""
    from osil.nn.weightnorm import WNLinear
    from osil.stacking.learning.network import _two_linears

    with torch.random.fork_rng():
        torch.manual_seed(3)
        a, b = WNLinear(8, 2 * 8), WNLinear(8, 8)
    x = torch.randn(4, 5, 8, generator=gen(3), requires_grad=True)
    ya, yb = _two_linears(a, b, x, None)
    want_a, want_b = a(x), b(x)
    torch.testing.assert_close(ya, want_a, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(yb, want_b, rtol=1e-6, atol=1e-6)
    got = torch.autograd.grad((ya.sum() + 2 * yb.sum()), (x, a.v, b.g))
    want = torch.autograd.grad((want_a.sum() + 2 * want_b.sum()), (x, a.v, b.g))
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-6)
    seen = []
    handle = b.register_forward_hook(lambda mod, inputs, out: seen.append(out.shape))
    _two_linears(a, b, x, None)
    handle.remove()
    assert seen == [(4, 5, 8)]


def test_the_first_read_once_per_episode_gives_the_same_actions():
    """Step 0's temporal read computed once per embedding (what an actor caches for an episode)
    and cropped to a pass's frames and blocks gives the actions and maps of the pass that
    computes it, and those of the reference implementation."""
    from osil.stacking.learning.network import reference_implementation

    net = make_net(action_head="continuous", dropout_p=0.5).double().eval()
    demo = make_demo(LENGTHS, NBLOCKS, seed=15)
    demo = DemoBatch(demo.blocks.double(), demo.robot.double(), demo.mask, demo.block_mask)
    emb = net.embed_demo(demo, generator=gen(5), copies=3)
    obs = make_obs([0, 1, 2], NBLOCKS, seed=16)
    obs = Observation(obs.blocks.double(), obs.robot.double())
    plain = net.act(emb, obs)
    maps = net.attention_maps()
    with torch.no_grad():
        emb.first_read = net.context_net.first_read(emb)
    torch.testing.assert_close(net.act(emb, obs), plain, rtol=0, atol=1e-12)
    cached = net.attention_maps()
    for name in ("temporal/0", "temporal/1", "final"):
        torch.testing.assert_close(cached[name], maps[name], rtol=0, atol=1e-12, msg=name)
    with reference_implementation():
        torch.testing.assert_close(net.act(emb, obs), plain, rtol=0, atol=1e-12)
    # slots 1 and 2 alone: their rows cropped to the frames and blocks they use
    idx = (torch.arange(3)[:, None] * 3 + torch.tensor([1, 2])[None, :]).reshape(-1)  # (K*2,)
    frames = int(emb.time_mask[idx].sum(1).max())
    assert frames < emb.h.shape[1]  # demonstration 0 is the longest: a real crop
    cut = emb.crop(frames, 3)
    assert cut.h.shape[1:3] == (frames, 3) and cut.first_read[0].shape[-1] == frames
    one = Observation(obs.blocks[1:, :3], obs.robot[1:])
    small = DemoEmbedding(cut.h[idx], cut.time_mask[idx], cut.block_mask[idx], 3,
                          tuple(x[idx] for x in cut.first_read))
    torch.testing.assert_close(net.act(small, one), plain[1:], rtol=0, atol=1e-12)
    torch.testing.assert_close(net.attention_maps()["temporal/0"],
                               maps["temporal/0"][idx, :, :frames], rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------ masking


@pytest.mark.parametrize(("padding", "separate"), [("causal", False), ("same", True)])
def test_padding_blocks_and_steps_leaves_outputs_unchanged(padding, separate):
    net = make_net(conv_padding=padding, separate_head_queries=separate).eval()
    raw = make_demo(LENGTHS, NBLOCKS, seed=3)
    demo = downsample(raw, 0.8, gen(7))  # fixed downsampling, T' = 12, N = 5
    obs = make_obs(DEMO_INDEX.tolist(), NBLOCKS)
    emb = net.embed_demo(demo, select=False)
    out = net(emb, obs, DEMO_INDEX)
    maps = net.attention_maps()
    Tk, N = demo.blocks.shape[1], demo.blocks.shape[2]
    big = pad_demo(demo, Tk + 7, N + 4, fill=3.7)
    emb_big = net.embed_demo(big, select=False)
    out_big = net(emb_big, pad_obs(obs, N + 4, fill=-2.5), DEMO_INDEX)
    maps_big = net.attention_maps()
    torch.testing.assert_close(out_big, out, atol=1e-5, rtol=0)
    real = demo.mask[:, :, None] & demo.block_mask[:, None, :]  # (B, T', N)
    torch.testing.assert_close(emb_big.h[:, :Tk, :N][real], emb.h[real], atol=1e-5, rtol=0)
    torch.testing.assert_close(
        maps_big["temporal/2"][..., :Tk], maps["temporal/2"], atol=1e-6, rtol=0
    )
    torch.testing.assert_close(maps_big["final"][..., :N], maps["final"], atol=1e-6, rtol=0)
    assert bool((maps_big["final"][..., N:] == 0).all())
    # the unpadded demo 1 alone gives the same as its row in the mixed batch
    one = DemoBatch(demo.blocks[1:2, :, :2], demo.robot[1:2], demo.mask[1:2],
                    demo.block_mask[1:2, :2])
    one = select_frames(one, torch.arange(int(one.mask.sum()))[None])  # cut its padding
    i = DEMO_INDEX == 1
    obs1 = Observation(obs.blocks[i, :2], obs.robot[i])
    out1 = net(net.embed_demo(one, select=False), obs1, torch.zeros(int(i.sum()), dtype=torch.long))
    torch.testing.assert_close(out1, out[i], atol=1e-5, rtol=0)


def test_causal_conv_ignores_the_future_and_same_does_not():
    for padding, changes_past in [("causal", False), ("same", True)]:
        net = make_net(conv_padding=padding).eval()
        demo = make_demo([10], [3], seed=4)
        h0 = net.embed_demo(demo, select=False).h
        demo.blocks[0, 7:] += 1.0  # change the future of step 6
        h1 = net.embed_demo(demo, select=False).h
        past_changed = not torch.allclose(h0[:, :7], h1[:, :7], atol=1e-6)
        assert past_changed == changes_past
        assert not torch.allclose(h0[:, 7:], h1[:, 7:])


# ------------------------------------------------------------------------------ permutations


@pytest.mark.parametrize("separate", [False, True])
def test_permuting_block_labels_permutes_attention_and_keeps_action(separate):
    net = make_net(separate_head_queries=separate).eval()
    n = 5
    demo = downsample(make_demo([40, 33], [n, n], seed=6), 0.8, gen(2))
    obs = make_obs([0, 0, 1, 1], [n, n])
    idx = torch.tensor([0, 0, 1, 1])
    perm = torch.tensor([3, 0, 4, 1, 2])  # new slot i holds old block perm[i]
    pdemo = DemoBatch(demo.blocks[:, :, perm], demo.robot, demo.mask, demo.block_mask[:, perm])
    pobs = Observation(obs.blocks[:, perm], obs.robot)
    out = net(net.embed_demo(demo, select=False), obs, idx)
    m = net.attention_maps()
    pout = net(net.embed_demo(pdemo, select=False), pobs, idx)
    pm = net.attention_maps()
    torch.testing.assert_close(pout, out, atol=1e-5, rtol=0)
    for s in range(4):
        torch.testing.assert_close(pm[f"temporal/{s}"], m[f"temporal/{s}"], atol=1e-6, rtol=0)
        # spatial (B, N_query, H, N_key): both block axes permute
        torch.testing.assert_close(
            pm[f"spatial/{s}"], m[f"spatial/{s}"][:, perm][..., perm], atol=1e-6, rtol=0
        )
    torch.testing.assert_close(pm["final"], m["final"][..., perm], atol=1e-6, rtol=0)
    nb = m["neighbourhood/2"]  # (B, T', N, H, N)
    torch.testing.assert_close(pm["neighbourhood/2"], nb[:, :, perm][..., perm], atol=1e-6, rtol=0)
    # a relabelling of only the observation (not the demonstration) changes the policy
    wrong = net(net.embed_demo(demo, select=False), pobs, idx)
    assert not torch.allclose(wrong, out, atol=1e-3)


# ------------------------------------------------------------------------------ weight norm


def _collect_preactivations(net, *args, **kwargs):
    rec = []

    def hook(mod, inputs, kw, output):
        mask = kw.get("mask")
        if isinstance(mod, WNConv1d) and kw.get("time_axis") is None:
            y = output.transpose(1, 2)  # (B, L, C)
        else:
            y = output
        y = y.reshape(-1, y.shape[-1]) if mask is None else y[mask.expand(y.shape[:-1])]
        rec.append((mod, y))

    handles = [m.register_forward_hook(hook, with_kwargs=True) for _, m in weightnorm_layers(net)]
    with torch.no_grad():
        net(*args, **kwargs)
    for h in handles:
        h.remove()
    return rec


def test_data_dependent_init_normalises_every_layer():
    net = make_net().train()
    demo = make_demo(LENGTHS, NBLOCKS, seed=8)
    obs = make_obs(DEMO_INDEX.tolist(), NBLOCKS, seed=9)
    before = _collect_preactivations(net, demo, obs, DEMO_INDEX, generator=gen(5))
    assert max(abs(y.std(0, unbiased=False).mean().item() - 1) for _, y in before) > 0.3
    data_dependent_init(net, demo, obs, DEMO_INDEX, generator=gen(5))
    rec = _collect_preactivations(net, demo, obs, DEMO_INDEX, generator=gen(5))
    names = {id(m): n for n, m in weightnorm_layers(net)}
    assert len(rec) == len(names)  # every layer reached once
    for mod, y in rec:
        name = names[id(mod)]
        mean, std = y.mean(0), y.std(0, unbiased=False)
        assert mean.abs().max() < 1e-4, name
        if name == "context_net.temporal_query.0":  # its input is the zero initial LSTM output
            assert std.max() < 1e-6
        else:
            torch.testing.assert_close(std, torch.ones_like(std), atol=1e-3, rtol=0, msg=name)


def test_weightnorm_layers_exclude_masked_positions():
    g = gen(11)
    lin = WNLinear(6, 4)
    x = torch.randn(3, 10, 6, generator=g)
    mask = torch.rand(3, 10, generator=g) > 0.4
    x[~mask] = 1e3  # outliers at masked positions must not affect the init
    data_dependent_init(lin, x, mask=mask)
    y = lin(x)[mask]
    torch.testing.assert_close(y.mean(0), torch.zeros(4), atol=1e-4, rtol=0)
    torch.testing.assert_close(y.std(0, unbiased=False), torch.ones(4), atol=1e-4, rtol=0)
    # the weight keeps the w = g v / ||v|| form
    torch.testing.assert_close(lin.weight.norm(dim=1), lin.g.detach())

    conv = WNConv1d(5, 3, kernel_size=2, dilation=2, padding="causal")
    x = torch.randn(4, 5, 12, generator=g)
    tmask = torch.arange(12)[None] < torch.tensor([12, 5, 9, 1])[:, None]
    x.masked_fill_(~tmask[:, None], 50.0)
    data_dependent_init(conv, x, mask=tmask)
    y = conv(x, mask=tmask).transpose(1, 2)[tmask]  # (real steps, 3)
    torch.testing.assert_close(y.mean(0), torch.zeros(3), atol=1e-4, rtol=0)
    torch.testing.assert_close(y.std(0, unbiased=False), torch.ones(3), atol=1e-4, rtol=0)
    # masked steps read as zeros, like the zero padding past the sequence end
    short = conv(x[1:2, :, :5])
    torch.testing.assert_close(conv(x[1:2], mask=tmask[1:2])[..., :5], short)


@pytest.mark.parametrize("padding", ["causal", "same"])
@pytest.mark.parametrize("kernel,dilation", [(2, 1), (2, 4), (3, 2), (2, 16)])
def test_channels_last_conv_equals_the_conv1d_path(padding, kernel, dilation):
    """The (B, T, N, C) path of WNConv1d (time_axis) is the same convolution as F.conv1d on
    (B*N, C, T), masked steps and data-dependent init included."""
    g = torch.Generator().manual_seed(3)
    B, T, N, C = 3, 11, 4, 5
    x = torch.randn(B, T, N, C, generator=g)
    mask = torch.rand(B, T, N, generator=g) > 0.3
    a = WNConv1d(C, 6, kernel_size=kernel, dilation=dilation, padding=padding)
    b = WNConv1d(C, 6, kernel_size=kernel, dilation=dilation, padding=padding)
    b.load_state_dict(a.state_dict())
    to_bcl = lambda t: t.permute(0, 2, 3, 1).reshape(B * N, -1, T)  # noqa: E731
    m_bl = mask.permute(0, 2, 1).reshape(B * N, T)
    data_dependent_init(a, to_bcl(x), mask=m_bl)
    data_dependent_init(b, x, mask=mask, time_axis=1)
    torch.testing.assert_close(b.g, a.g, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(b.bias, a.bias, atol=1e-5, rtol=1e-5)
    ref = a(to_bcl(x), mask=m_bl).reshape(B, N, 6, T).permute(0, 3, 1, 2)  # (B, T, N, 6)
    torch.testing.assert_close(b(x, mask=mask, time_axis=1), ref, atol=1e-5, rtol=1e-5)


def test_eval_weight_cache_follows_parameter_updates():
    """Without autograd a weight-normalised layer reuses its weight; an optimizer step or
    load_state_dict must still show up in the next no-grad forward."""
    lin = WNLinear(3, 4)
    x = torch.randn(5, 3, generator=torch.Generator().manual_seed(0))
    fresh = lambda: torch.nn.functional.linear(  # noqa: E731
        x, lin.g[:, None] * lin.v / lin.v.norm(dim=1, keepdim=True), lin.bias)
    with torch.no_grad():
        torch.testing.assert_close(lin(x), fresh())
    opt = torch.optim.Adamax(lin.parameters(), lr=0.1)
    lin(x).sum().backward()
    opt.step()
    with torch.no_grad():
        torch.testing.assert_close(lin(x), fresh())
        lin.load_state_dict({k: v * 2 for k, v in lin.state_dict().items()})
        torch.testing.assert_close(lin(x), fresh())


# ------------------------------------------------------------------------------ training


@pytest.mark.parametrize("head", ["discrete", "continuous"])
def test_both_heads_overfit_a_tiny_problem(head):
    net = make_net(action_head=head, dropout_p=0.5)
    demo = make_demo([12, 9, 14, 10], [3, 2, 4, 3], seed=12)
    idx = torch.arange(4).repeat_interleave(4)  # 16 observations over 4 demonstrations
    obs = make_obs(idx.tolist(), [3, 2, 4, 3], seed=13)
    g = gen(14)
    target = torch.rand(16, 4, generator=g) * 2 - 1
    target[:, 3] = torch.where(target[:, 3] > 0, 1.0, -1.0)  # grip open / closed
    data_dependent_init(net, demo, obs, idx, generator=gen(15))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    net.train()
    losses = []
    for _ in range(25):
        loss = net.loss(net(demo, obs, idx, generator=g), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(math.isfinite(v) for v in losses)
    assert sum(losses[-5:]) / 5 < 0.3 * sum(losses[:5]) / 5, losses


def test_discrete_loss_matches_binned_cross_entropy():
    net = make_net(bins=(11, 11, 11, 2))
    logits = torch.randn(5, 4, 11, generator=gen(0))
    logits[:, 3, 2:] = -1e9
    target = torch.tensor([[-1.0, 0.0, 0.19, 1.0]] * 5)
    bins = net.action_to_bins(target)
    assert bins[0].tolist() == [0, 5, 6, 1]
    expect = sum(torch.nn.functional.cross_entropy(logits[:, a], bins[:, a]) for a in range(4))
    torch.testing.assert_close(net.loss(logits, target), expect)


# ------------------------------------------------------------------------------ ensembles


@pytest.mark.parametrize("head", ["discrete", "continuous"])
def test_ensemble_averages_over_downsampled_copies(head):
    net = make_net(action_head=head, dropout_p=0.7).eval()
    demo = make_demo(LENGTHS, NBLOCKS, seed=16)
    obs = make_obs(DEMO_INDEX.tolist(), NBLOCKS, seed=17)
    K, B = 4, 3
    emb = net.embed_demo(demo, generator=gen(18), copies=K)
    per_copy = []
    for k in range(K):
        out = net(emb, obs, DEMO_INDEX + k * B)  # rows of copy k
        per_copy.append(out.softmax(-1) if head == "discrete" else out)
    per_copy = torch.stack(per_copy)  # (K, B_obs, ...)
    assert not torch.allclose(per_copy[0], per_copy[1], atol=1e-4)  # copies really differ
    pred = net.predict(emb, obs, DEMO_INDEX)
    torch.testing.assert_close(pred, per_copy.mean(0), atol=1e-6, rtol=0)
    act = net.act(emb, obs, DEMO_INDEX)
    if head == "discrete":
        expect = net.bin_centers.gather(1, per_copy.mean(0).argmax(-1).t()).t()
    else:
        expect = per_copy.mean(0)
    torch.testing.assert_close(act, expect, atol=1e-6, rtol=0)
    # a single copy is the plain greedy action of that copy
    one = DemoEmbedding(emb.h[:B], emb.time_mask[:B], emb.block_mask[:B])
    torch.testing.assert_close(net.predict(one, obs, DEMO_INDEX), per_copy[0], atol=1e-6, rtol=0)


def test_input_scaling_equals_feeding_scaled_inputs():
    """pos_scale / robot_scale preprocessing = the unscaled network on pre-scaled inputs."""
    scaled = make_net(seed=3, pos_scale=10.0, robot_scale=(20.0, 1.0)).eval()
    plain = make_net(seed=3).eval()
    plain.load_state_dict(scaled.state_dict())
    demo = make_demo(LENGTHS, NBLOCKS, seed=20)
    obs = make_obs(DEMO_INDEX.tolist(), NBLOCKS, seed=21)
    rs = torch.tensor([20.0, 1.0])
    demo2 = DemoBatch(demo.blocks * 10, demo.robot * rs, demo.mask, demo.block_mask)
    obs2 = Observation(obs.blocks * 10, obs.robot * rs)
    a = scaled(demo, obs, DEMO_INDEX, generator=gen(22))
    b = plain(demo2, obs2, DEMO_INDEX, generator=gen(22))
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(a, plain(demo, obs, DEMO_INDEX, generator=gen(22)), atol=1e-3)
    with pytest.raises(ValueError, match="robot_scale"):
        StackingNetConfig(robot_scale=(1.0,))


def test_logistic_grip_loss_and_greedy_grip():
    """grip_loss="logistic": xyz l2 + BCE on the grip logit; the greedy grip is +-1."""
    net = make_net(seed=4, action_head="continuous", grip_loss="logistic").eval()
    out = torch.tensor([[0.1, -0.2, 0.3, 2.0], [0.0, 0.0, 0.0, -1.0]])
    target = torch.tensor([[0.0, 0.0, 0.0, 1.0], [0.5, 0.5, 0.5, -1.0]])
    l2 = torch.tensor([0.01 + 0.04 + 0.09, 0.75])
    bce = torch.nn.functional.softplus(torch.tensor([-2.0, -1.0]))  # -log sigmoid(+-logit)
    torch.testing.assert_close(net.loss(out, target), (l2 + bce).mean())
    demo = make_demo(LENGTHS, NBLOCKS, seed=23)
    obs = make_obs(DEMO_INDEX.tolist(), NBLOCKS, seed=24)
    emb = net.embed_demo(demo, generator=gen(25), copies=3)
    act = net.act(emb, obs, DEMO_INDEX)
    logit = net.predict(emb, obs, DEMO_INDEX)[:, -1]
    torch.testing.assert_close(act[:, -1], torch.where(logit >= 0, 1.0, -1.0))
    with pytest.raises(ValueError, match="grip_loss"):
        StackingNetConfig(grip_loss="hinge")


def test_attention_init_scale_multiplies_every_scoring_vector():
    from osil.nn.attention import SoftAttention

    base, sharp = make_net(seed=5), make_net(seed=5, attention_init_scale=4.0)
    pairs = [(a, b) for a, b in zip(base.modules(), sharp.modules(), strict=True)
             if isinstance(a, SoftAttention)]
    assert len(pairs) >= 4  # neighbourhood, temporal, spatial and final attention
    for a, b in pairs:
        torch.testing.assert_close(b.v, 4.0 * a.v)
    other = {k: v for k, v in sharp.state_dict().items() if not k.endswith(".v")}
    for k, v in other.items():
        torch.testing.assert_close(v, base.state_dict()[k])


@pytest.mark.parametrize("grip_loss", ["l2", "logistic"])
def test_grip_switch_weight_is_a_weighted_mean(grip_loss):
    """Samples whose grip label flips the last grip command weigh grip_switch_weight."""
    net = make_net(action_head="continuous", grip_loss=grip_loss, grip_switch_weight=5.0)
    plain = make_net(action_head="continuous", grip_loss=grip_loss)
    out = torch.tensor([[0.1, 0.0, 0.0, 0.5], [0.0, 0.2, 0.0, -0.5], [0.0, 0.0, 0.3, 0.2]])
    target = torch.tensor([[0.0, 0.0, 0.0, -1.0], [0.0, 0.0, 0.0, -1.0], [0.0, 0.0, 0.0, 1.0]])
    last = torch.tensor([1.0, -1.0, 1.0])  # sample 0 closes: a switch
    per = torch.stack([plain.loss(out[i : i + 1], target[i : i + 1]) for i in range(3)])
    w = torch.tensor([5.0, 1.0, 1.0])
    torch.testing.assert_close(net.loss(out, target, last_grip=last), (w * per).sum() / w.sum())
    torch.testing.assert_close(net.loss(out, target), per.mean())  # no last_grip: unweighted
    torch.testing.assert_close(plain.loss(out, target, last_grip=last), per.mean())
