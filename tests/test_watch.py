"""``osil.stacking.watch`` and ``osil watch``: a shipped policy on a layout of one's choice."""

from __future__ import annotations

import pytest

from osil import cli
from osil.stacking import watch as W
from osil.stacking.learning import shipped
from osil.stacking.world.render import gl_available

pytestmark = pytest.mark.skipif(shipped.card("small") is None,
                                reason="no policies shipped for small")


def test_a_bad_layout_is_refused_with_how_to_write_one(capsys):
    with pytest.raises(ValueError, match="beyond 'j'"):
        W.watch("abk", video=False)
    assert cli.main(["watch", "a b"]) == 2
    assert "no stacking" in capsys.readouterr().err


def test_a_missing_policy_says_which_are_shipped(tmp_path, monkeypatch):
    monkeypatch.setattr(shipped, "repo_root", lambda: tmp_path)
    with pytest.raises(W.PolicyNotShipped, match="none is shipped there"):
        W.shipped_policy("dagger", "small")
    with pytest.raises(ValueError, match="unknown method"):
        W.shipped_policy("dagr", "small")


def test_the_shipped_policy_is_the_methods_own():
    net, card = W.shipped_policy("snapshot", "small")
    assert net.config.conditioning == "snapshot" and not net.training
    assert card["scale"] == "small" and card["iteration"] > 0


def test_the_cli_lists_its_commands_and_refuses_others(capsys):
    assert cli.main([]) == 0 and "watch" in capsys.readouterr().out
    assert cli.main(["train"]) == 2 and "unknown command" in capsys.readouterr().err


def test_a_watch_without_video_reports_the_episode_the_same_way_twice():
    a = W.watch("ab", seed=3, video=False)
    b = W.watch("ab", seed=3, video=False)
    assert a.row == b.row and a.video is None
    assert a.outcome == a.row["outcome"] and a.steps <= a.time_limit
    assert a.stages == 1 and 0 <= a.stages_completed <= 1
    assert a.success == (a.outcome == "success")
    assert "'ab'" in str(a) and "shipped small policies" in str(a)


@pytest.mark.skipif(not gl_available(), reason="no offscreen OpenGL")
def test_the_cli_writes_a_playable_video_of_demonstration_and_policy(tmp_path, capsys):
    import imageio_ffmpeg

    out = tmp_path / "run.mp4"
    assert cli.main(["watch", "ab", "--seed", "1", "--out", str(out), "--height", "96"]) == 0
    printed = capsys.readouterr().out
    assert str(out) in printed
    frames, _ = imageio_ffmpeg.count_frames_and_secs(str(out))
    result = W.watch("ab", seed=1, video=False)
    assert frames >= result.steps + 1  # a frame before every step and one after the last


@pytest.mark.skipif(not gl_available(), reason="no offscreen OpenGL")
def test_the_widget_runs_the_layout_typed_and_shows_an_error_for_a_bad_one(capsys):
    pytest.importorskip("ipywidgets")
    box = W.widget("ab", seed=1, height=96)
    box.layout_box.value = "abk"
    box.button.click()
    assert "error: invalid layout 'abk'" in capsys.readouterr().out
    assert not box.button.disabled  # ready for the next try
    box.layout_box.value = "ab"
    box.button.click()
    shown = capsys.readouterr().out
    assert "dagger on 'ab' (seed 1)" in shown and ".mp4" in shown
