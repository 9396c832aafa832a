"""Block stacking configs and their scale presets: the data (``"stacking_data"``), the policies
(``"stacking"``) and the studies of notebook 04 (``"stacking_studies"``); the shared machinery
is :mod:`osil.config`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from osil.config import (
    SCALES,
    bool_field,
    choice_field,
    field_label,
    float_field,
    int_field,
    optional_int_field,
    positive_float,
    positive_int,
    register,
    seed_field,
    tuple_field,
)
from osil.validate import check_choice, check_int


def _bins(cfg) -> None:
    # Every dimension needs 2 bins: StackingNetConfig refuses fewer, and one bin (always the
    # centre 0) carries nothing. The grip may have more than 2: its command is binary (grip >= 0
    # opens, osil.stacking.world.task) and the head's grid (the upper half opens) splits any
    # count >= 2 into close / open.
    from osil.stacking.world.actions import ACTION_DIM  # numpy only

    tuple_field(cfg, name="bins", check_item=lambda label, v: check_int(label, v, min=2),
           what="bin counts (dx, dy, dz, grip), each >= 2", length=ACTION_DIM)


@dataclass(frozen=True)
class StackingDataConfig:
    """Block stacking data (paper section 5): task set, demonstrations, demonstrator checks."""

    split_seed: int = 0
    """Seed of the 140 training / 43 test layout split (``osil.stacking.world.layouts``)."""
    train_max_stages: int = 7
    """Collect training demonstrations for the training layouts with at most this many stages
    (7 covers them all)."""
    test_max_stages: int = 8
    """Collect held-out demonstrations for the test layouts with at most this many stages
    (8 covers them all)."""
    layouts_per_stage: int = 0
    """If > 0, at most this many layouts per stage count and split (0: all of them)."""
    demos_per_task: int = 24
    """Successful training demonstrations per training layout (the paper: 1000; >= 2: training
    pairs one with another). ``small`` keeps all 140 training layouts with 24 each rather than
    fewer layouts with more: generalising to the test layouts needs many layouts, and notebook
    01 collects 24 + 10 per layout within its ~45 min on 2 cores."""
    test_demos_per_task: int = 10
    """Successful demonstrations per layout held out for evaluation (conditioning on unseen
    demonstrations), for training and test layouts alike (an evaluation with more episodes per
    layout cycles through them, each episode from its own initial state)."""
    noise_std: float = 0.1
    """Std of the Gaussian noise injected into the demonstrator's actions (in [-1, 1])."""
    demos_per_shard: int = 10
    """Demonstrations per collection job (the unit a killed collection resumes from)."""
    max_attempts_per_demo: int = 4
    """A shard gives up after this many attempts per wanted demonstration (failures are not
    stored; a shard that cannot fill its quota raises with the layout's success rate)."""
    workers: int = 2
    """Worker processes for collection and demonstrator evaluation."""
    demonstrator_max_stages: int = 8
    """Evaluate the scripted demonstrator on layouts of 1..this many stages."""
    demonstrator_episodes: int = 40
    """Demonstrator episodes per stage count (spread over that count's layouts), per noise
    setting, for the Demo column and Table 7."""
    seed: int = 0
    """Master seed of block placements and injected noise."""

    def __post_init__(self):
        seed_field(self, "split_seed")
        int_field(self, "train_max_stages", 1)
        int_field(self, "test_max_stages", 1)
        int_field(self, "layouts_per_stage", 0)
        int_field(self, "demos_per_task", 2)  # the policies' paired sampler needs two per task
        int_field(self, "test_demos_per_task", 1)
        float_field(self, "noise_std", min=0.0)
        for name in ("demos_per_shard", "max_attempts_per_demo", "workers",
                     "demonstrator_max_stages", "demonstrator_episodes"):
            int_field(self, name, 1)
        seed_field(self, "seed")


def _stacking_data_presets() -> dict[str, StackingDataConfig]:
    small = StackingDataConfig()
    ci = dataclasses.replace(
        small, train_max_stages=1, test_max_stages=2, layouts_per_stage=2, demos_per_task=3,
        test_demos_per_task=2, demos_per_shard=3, demonstrator_max_stages=2,
        demonstrator_episodes=2,
    )
    paper = dataclasses.replace(
        small, train_max_stages=7, test_max_stages=8, demos_per_task=1000,
        test_demos_per_task=100, demos_per_shard=50, workers=16, demonstrator_episodes=1000,
    )
    return {"ci": ci, "small": small, "paper": paper}


register("stacking_data", StackingDataConfig, _stacking_data_presets())


# osil.stacking.world.task.OUTCOME_CHECK_EVERY (a test holds them equal; configs do not import
# the world)
MIN_FREEZE_STOP_STEPS = 5


@dataclass(frozen=True)
class StackingConfig:
    """Block stacking policies (paper sections 4-5, appendix B): BC, DAgger, Snapshot and
    Final-state variants, their training, evaluation and stage-wise learning curves."""

    data_scale: str = "small"
    """Scale preset of the ``stacking_data`` config the policies train and evaluate on."""
    methods: tuple[str, ...] = ("bc", "dagger", "snapshot", "final_state")
    """Variants (default: the paper's four; the Demo policy is always evaluated): ``bc`` (full
    demonstration, behavioural cloning), ``dagger`` (full, DAgger),
    ``snapshot`` (stage-end frames, DAgger), ``final_state`` (last frame, DAgger), all four with
    ``action_head``; ``bc_continuous`` / ``dagger_continuous`` and ``bc_discrete`` /
    ``dagger_discrete`` (``bc`` / ``dagger`` with the l2 / the cross-entropy head whatever
    ``action_head`` says: the measurement behind the default head), ``snapshot_bc`` /
    ``final_state_bc`` (the BC pre-training of ``snapshot`` / ``final_state`` evaluated on its
    own; no extra training). A pinned method of the default head listed beside ``bc`` /
    ``dagger`` is swapped for the other head's (``experiment.resolve_methods``), so a list
    meant as a head comparison compares the two heads whichever ``action_head`` is set."""
    max_stages: int | None = None
    """Train and evaluate only on the data's tasks with at most this many stages (None: all)."""
    D: int = 32
    """Per-block embedding size of the demonstration and context networks (paper: 64)."""
    heads: int = 2
    """Query heads of the attention layers."""
    hidden: tuple[int, ...] = (128, 128)
    """Manipulation network MLP widths (paper: not stated; 256 x 2 in the network default)."""
    action_head: str = "discrete"
    """``discrete`` (cross-entropy over ``bins`` per dimension; ensembles average distributions; the
    greedy action is the most likely bin) or ``continuous`` (l2 on the noise-free action; ensembles
    average means). Default by measurement at ``small`` with 11 bins (full demonstration, 15k BC
    iterations; train 1 stage n = 200 / train 2 stages n = 400 / test 2 stages n = 120): without
    weight averaging, BC 79.0 / 35.2 / 35.0% with CE against 75.5 / 6.0 / 9.2% with l2, DAGGER after
    2 rounds 100 / 92.0 / 97.5% against 82.5 / 18.2 / 20.8%; with ``ema_decay = 0.999`` (the
    committed figures), BC 66.5 / 2.5 / 3.3% against 70.0 / 4.5 / 0.0%, DAGGER after 3 rounds 100 /
    91.8 / 95.0% against 98.5 / 32.2 / 15.8% (99.0 / 46.0 / 37.5% in an earlier run whose rollouts
    batched differently: the l2 DAGGER's spread). (l2 caught up only with twice the BC budget and
    weight averaging: 98.0 / 88.0 / 86.7% BC at 30k iterations.)"""
    bins: tuple[int, ...] = (15, 15, 15, 2)
    """Points per action dimension of the discrete head's grid (dx, dy, dz, grip), each >= 2,
    evenly spaced over [-1, 1] with both ends (``network.ActionGrid``). 15 is the smallest grid
    through which the scripted demonstrator still stacks at every stage count 1-8
    (``tests/test_ceiling.py``; 11 stalls it, ``docs/methods.md``, "The action grid")."""
    dropout_p: float = 0.95
    """Temporal dropout: share of demonstration steps thrown away, in [0, 1) (section 4.1; only the
    full-demonstration variants read it). The ``small`` preset uses 0.8: our demonstrations are
    recorded at the control rate (~50 steps a stage), where 0.95 keeps 3 frames of a one-stage
    demonstration (0.8 keeps 10)."""
    max_frames_per_stage: int = 0
    """If > 0, temporal dropout keeps at most this many frames of each stage: stage ``s`` keeps
    ``min(ceil(L_s (1 - dropout_p)), max_frames_per_stage)`` of its ``L_s`` steps, drawn within
    the stage, so that the frames (and the cost) of a demonstration grow with its stages, not
    with how finely it was recorded. It reads the stored stage ends (the segmentation the paper
    gives only to Snapshot), so the full-demonstration policy then sees them. 0 = the paper's
    rule over the whole demonstration (every preset)."""
    batch_tasks: int = 8
    """Conditioning demonstrations (tasks drawn with replacement) per batch."""
    batch_grouping: str = "none"
    """``none``: a batch's tasks are drawn uniformly with replacement (the paper); ``stages``:
    all tasks of a batch share their number of stages (a stage count is drawn in proportion to
    its tasks, then tasks uniformly within it: every task keeps its chance per draw, only
    which tasks share a batch changes). A batch is padded to its longest demonstration, so
    mixing 1- and 7-stage tasks spends most of the compute on padding."""
    pairs_per_demo: int = 8
    """Observation-action pairs per conditioning demonstration (from another trajectory)."""
    bc_iterations: int = 3000
    """Behavioural cloning iterations (also the pre-training of every DAgger variant)."""
    dagger_rounds: int = 2
    """DAgger rounds after the BC pre-training (each: roll out, label, aggregate, retrain); 0:
    the DAgger methods are their BC pre-training."""
    dagger_episodes_per_task: int = 8
    """Rollouts per training task per DAgger round."""
    dagger_iterations: int = 1500
    """Training iterations per DAgger round."""
    eval_dagger_rounds: bool = True
    """Also evaluate every DAgger method's policy after each round before its last (its round 0
    is its BC partner's evaluation): the "success by round" table of notebook 03. Costs one
    evaluation per intermediate round and method (none with one round)."""
    ema_decay: float = 0.0
    """In (0, 1): act with an exponential moving average of the weights (Polyak averaging, updated
    after every step with this decay; it spans ~1/(1 - decay) iterations) instead of the last
    iterate: evaluation, stage-wise curves and DAgger rollouts use the average, training is
    unchanged. 0 = off (the last iterate, as the paper)."""
    dagger_beta: float = 0.5
    """DAgger's mixture policy (Ross et al. 2011): in round r's rollouts each step executes the
    scripted labeller's action instead of the policy's with probability ``dagger_beta ** r``
    (0: the policy alone). Measured (Snapshot, one round of 5k iterations from the same BC
    checkpoint, stage-wise success on stages 1 / 2, n = 60 / 40): 0 gave 35% / 2.5%, 0.5 gave
    100% / 27.5%, against 78% / 27.5% before the round."""
    iterations_per_epoch: int = 100
    """Iterations per epoch (one history row; checkpoints every epoch)."""
    stagewise_every_epochs: int = 10
    """Stage-wise evaluation (appendix B.5, Figure 7) every this many epochs (0: never)."""
    stagewise_episodes: int = 2
    """Stage-wise episodes per training task and stage at each evaluation point."""
    stagewise_episodes_per_stage: int = 0
    """If > 0, replaces ``stagewise_episodes``: at each point, this many one-stage episodes per
    stage index, spread round-robin over the training tasks that have that stage (with 140
    tasks, two per task and stage would be 1 150 episodes a point)."""
    probe_every_epochs: int = 0
    """Learning curve of the full-demonstration policies (``bc``'s training and ``dagger``'s
    rounds): every this many epochs, full-task success of the acting weights on a fixed probe
    of held-out demonstrations (the same episodes at every point, training and test tasks),
    added to the epoch's history row (``evaluation.ProbeCallback``; 0: never)."""
    probe_episodes_per_cell: int = 10
    """Probe episodes per cell (split x number of stages) at each learning-curve point,
    spread over the cell's tasks (the first episodes of the final evaluation's)."""
    ensemble: int = 10
    """K downsampled copies of the demonstration whose predictions are averaged (full)."""
    eval_steps_per_stage: int | None = None
    """Time limit of a learned or scripted policy's episodes, in control steps per stage: a full
    episode of ``S`` stages (from stage ``k``) gets ``eval_steps_per_stage * (S - k)``, a
    one-stage episode this many. Every evaluation, DAgger rollout and stage-wise point uses it;
    demonstration collection keeps the environment's own limit. None: that limit
    (``osil.stacking.world.task.STEPS_PER_STAGE``, 120). The paper gives none. ``small`` uses 90:
    in its 120-step evaluation the learned policies' successful episodes took a median 45 and
    at most 108 steps a stage (99th percentile <= 75), the scripted demonstrator's at most 73,
    and 90 would have turned 1 of 817 learned successes into a time-out while cutting 23% of
    the learned policies' steps (most of them are in episodes that time out)."""
    freeze_stop_steps: int = 0
    """End a learned or scripted policy's episode as it would have ended run on (a time-out, or
    a final failure at the task's next failure check) once it has
    executed the same zero-motion action, the grip open, this many steps in a row with nothing
    moving (no block, the gripper and its fingers by more than 0.1 mm over the stretch;
    ``osil.stacking.learning.lockstep``); 0: every episode runs to its limit (the paper's
    evaluation). Every evaluation, stage-wise point and probe uses it, never a DAgger rollout.
    A learned policy that fails mostly stops moving and stays still to the limit, so this cuts
    most of an evaluation's steps; it is a measured rule, not an exact one
    (``benchmarks/stacking_freeze_stop.py`` compares it with full-length runs;
    docs/long_horizons.md has the measurement behind ``small``'s 20: the scripted demonstrator
    holds still at most 4 steps in a row). At least 5 when on: the task checks for success
    every 5 steps, and a shorter stop could cut a settled success before its check."""
    eval_episodes_per_task: int = 10
    """Evaluation episodes per task, each conditioned on a different held-out demonstration
    (cycled when the task has fewer; the paper: 100)."""
    eval_min_episodes_per_cell: int = 0
    """At least this many final-evaluation episodes per cell (split x number of stages): a task
    gets ``max(eval_episodes_per_task, ceil(this / tasks in its cell))`` episodes, so that
    cells of few layouts (3 test layouts of 8 stages) still get their count. 0: off."""
    round_eval_min_episodes_per_cell: int = 0
    """The same minimum for the evaluations of the DAgger rounds before the last (with
    ``round_eval_episodes_per_task``). 0: off."""
    round_eval_episodes_per_task: int | None = None
    """Episodes per task of the evaluations of the DAgger rounds before the last (the "success
    by round" table, ``eval_dagger_rounds``); None: ``eval_episodes_per_task``. Fewer make the
    table cheaper (its rows carry their episode counts and intervals); the final policies always
    get ``eval_episodes_per_task``."""
    eval_workers: int = 2
    """Worker processes for evaluation and DAgger rollouts."""
    train_workers: int = 1
    """Processes training methods side by side (methods that share a BC pre-training stay in
    one); each trains on ``torch_threads`` threads and evaluates with
    ``max(1, eval_workers // processes)`` workers (fewer processes than this when there are
    fewer training runs). 1: everything in this process."""
    batch_envs: int = 16
    """Environments stepped in lockstep per worker (one network forward per step)."""
    torch_threads: int = 1
    """Torch intra-op threads (1: measured fastest on a shared 2-core CPU)."""
    grip_loss: str = "l2"
    """Continuous head: ``l2`` on the grip too, or ``logistic`` (binary cross-entropy on the
    open/close sign; the greedy grip is +-1)."""
    grip_switch_weight: float = 1.0
    """Loss weight (> 0) of the (rare) samples whose grip label switches the last grip command."""
    attention_init_scale: float = 1.0
    """Initial scale of the attention scoring vectors (1: default init)."""
    pos_scale: float = 10.0
    """Input preprocessing: block positions (m) x this before the network (10: 10 cm -> 1)."""
    robot_scale: tuple[float, ...] = (20.0, 1.0)
    """Input preprocessing: gripper state (opening in m, grip command +-1) x these."""
    seed: int = 0
    """Master seed of network init, batches, rollouts and evaluation placements."""

    def __post_init__(self):
        from osil.stacking.methods import METHODS  # torch-free, unlike osil.stacking.learning

        choice_field(self, "data_scale", SCALES)
        # repeats allowed: experiment.resolve_methods drops them
        tuple_field(self, "methods", lambda label, m: check_choice(label, m, METHODS),
               "method names")
        optional_int_field(self, "max_stages", 1, "all stages")
        int_field(self, "D", 1)
        int_field(self, "heads", 1)
        tuple_field(self, "hidden", positive_int, "layer widths >= 1")
        choice_field(self, "action_head", ("discrete", "continuous"))
        _bins(self)
        float_field(self, "dropout_p", min=0.0, max=1.0, max_open=True)  # 1 would keep no step
        int_field(self, "max_frames_per_stage", 0)
        choice_field(self, "batch_grouping", ("none", "stages"))
        for name in ("batch_tasks", "pairs_per_demo", "bc_iterations"):
            int_field(self, name, 1)
        int_field(self, "dagger_rounds", 0)  # 0: the DAgger methods are their BC pre-training
        int_field(self, "dagger_episodes_per_task", 1)
        int_field(self, "dagger_iterations", 1)
        bool_field(self, "eval_dagger_rounds")
        float_field(self, "ema_decay", min=0.0, max=1.0, max_open=True)  # 1 would never move
        float_field(self, "dagger_beta", min=0.0, max=1.0)  # a probability per round
        int_field(self, "iterations_per_epoch", 1)
        int_field(self, "stagewise_every_epochs", 0)
        int_field(self, "probe_every_epochs", 0)
        for name in ("stagewise_episodes", "ensemble", "eval_episodes_per_task",
                     "probe_episodes_per_cell"):
            int_field(self, name, 1)
        for name in ("stagewise_episodes_per_stage", "eval_min_episodes_per_cell",
                     "round_eval_min_episodes_per_cell"):
            int_field(self, name, 0)
        optional_int_field(self, "round_eval_episodes_per_task", 1, "eval_episodes_per_task")
        optional_int_field(self, "eval_steps_per_stage", 1, "the environment's STEPS_PER_STAGE")
        int_field(self, "freeze_stop_steps", 0)
        if 0 < self.freeze_stop_steps < MIN_FREEZE_STOP_STEPS:
            raise ValueError(
                f"StackingConfig.freeze_stop_steps must be 0 (off) or >= "
                f"{MIN_FREEZE_STOP_STEPS}, the steps between the task's success checks (a "
                f"shorter stop could cut a settled success); got {self.freeze_stop_steps}")
        for name in ("eval_workers", "train_workers", "batch_envs", "torch_threads"):
            int_field(self, name, 1)
        choice_field(self, "grip_loss", ("l2", "logistic"))
        # > 0: a weight of 0 drops the switch samples, and a batch of them alone would divide by 0
        float_field(self, "grip_switch_weight", min=0.0, min_open=True)
        float_field(self, "attention_init_scale", min=0.0, min_open=True)
        float_field(self, "pos_scale", min=0.0, min_open=True)
        tuple_field(self, "robot_scale", positive_float, "factors > 0 for (opening, grip command)",
               length=2)
        seed_field(self, "seed")


def _stacking_presets() -> dict[str, StackingConfig]:
    # small: every stage count (1-7 train, 2-8 test) on 2 cores in an afternoon; what each
    # choice measured is in docs/long_horizons.md and docs/results.md.
    # - batch_grouping: long demonstrations pad little. No per-stage frame cap
    #   (max_frames_per_stage): it reads the demonstrations' stage ends, which the paper gives
    #   only to Snapshot, so the full-demonstration policies would see the segmentation.
    # - dropout_p 0.8, not 0.95: at the control rate 0.95 keeps ~3 frames a stage.
    # - ema_decay 0.999: single end-of-round checkpoints swing by tens of points.
    # - evaluation is most of the budget: >= 100 episodes per (split, stage count) cell, and
    #   the DAgger round before the last is not evaluated (eval_dagger_rounds).
    # - eval_workers 2 with train_workers 2: each training process evaluates in-process; 4
    #   (two workers each) was measured slower on 2 cores, its extra processes taking CPU from
    #   the training on the critical path (speed only, in no key; docs/long_horizons.md).
    # - stage-wise points: 20 one-stage episodes per stage index, not per task and stage.
    # - eval_steps_per_stage 90: episodes that time out are most of the evaluation's steps,
    #   and successes take <= 75 steps a stage in 99 of 100 (the field's docstring).
    # - learning curve: a probe point every 3 000 iterations (12 in BC, one per DAgger round),
    #   10 episodes per cell (140 a point; the pooled split intervals decide the plateau).
    # - freeze_stop_steps 20: a policy still for 20 steps stays still (the field's docstring).
    # - bc_iterations 36 000: at 12 000 the BC probe points agreed, but the training loss was
    #   still falling in the last DAgger round after them (1.635 to 1.546), and 12 000 more
    #   BC iterations on the recentring labels (DemoParams(recenter_tol=0.02)) took one-stage
    #   success from 9% to 64% (n = 100 each): the probe's intervals hid learning that was
    #   going on (evaluation.plateau_verdicts adds the loss; docs/long_horizons.md, "The
    #   learning curve"). At 24 000 the loss was still falling, and Snapshot's and Final
    #   state's BC continued to 36 000 went from 86 / 80% to 100 / 99% and from 89 / 66% to
    #   99 / 93% at one / two training stages (n = 100 each; docs/long_horizons.md, "Why
    #   Snapshot and Final state fell"); the faster network pays for part of the 12 000 more.
    # - dagger_rounds 3: the last two probe points of the DAgger rounds agreed from round 2 to
    #   round 3, which settled the training probe without lifting the longer tasks. The
    #   evaluation time the freeze stop saves pays for the third round.
    small = StackingConfig(
        bc_iterations=36_000, dagger_rounds=3, dagger_iterations=3_000,
        dagger_episodes_per_task=2, stagewise_every_epochs=30, stagewise_episodes_per_stage=20,
        eval_episodes_per_task=1, eval_min_episodes_per_cell=100, eval_dagger_rounds=False,
        round_eval_episodes_per_task=1, round_eval_min_episodes_per_cell=30,
        train_workers=2, eval_workers=2, dropout_p=0.8,
        batch_grouping="stages", ema_decay=0.999, eval_steps_per_stage=90,
        probe_every_epochs=30, probe_episodes_per_cell=10, freeze_stop_steps=20,
    )
    ci = dataclasses.replace(
        small, data_scale="ci", D=16, hidden=(64, 64), batch_tasks=4, pairs_per_demo=8,
        bc_iterations=40, dagger_rounds=1, dagger_episodes_per_task=2, dagger_iterations=20,
        iterations_per_epoch=10, stagewise_every_epochs=2, stagewise_episodes=1, ensemble=2,
        eval_episodes_per_task=2, round_eval_episodes_per_task=None, eval_workers=1,
        eval_min_episodes_per_cell=5, round_eval_min_episodes_per_cell=0,
        stagewise_episodes_per_stage=0, batch_envs=8, probe_every_epochs=2,
        probe_episodes_per_cell=1,
        train_workers=1, ema_decay=0.9,  # spans ~10 of its 40 iterations
    )
    # paper: from the dataclass defaults (the paper's choices: temporal dropout 0.95 over the
    # whole demonstration, uniformly drawn batches, the last iterate, all stages), not from
    # small, so that small's budget choices do not leak in. The rounds before the last get 5
    # episodes per task (the paper reports no by-round table; 100 would be 16 evaluations of
    # 18 300 episodes); stage-wise points every 5 000 iterations with 4 episodes per (task,
    # stage), priced by benchmarks/stacking_workload.py (stage-wise points cost more CPU than
    # training at finer settings).
    paper = dataclasses.replace(
        StackingConfig(), data_scale="paper", D=64, hidden=(256, 256), batch_tasks=64,
        bc_iterations=100_000, dagger_rounds=5, dagger_episodes_per_task=20,
        dagger_iterations=20_000, iterations_per_epoch=500, stagewise_every_epochs=10,
        stagewise_episodes=4, eval_episodes_per_task=100, round_eval_episodes_per_task=5,
        eval_workers=16, train_workers=4,
    )
    return {"ci": ci, "small": small, "paper": paper}


register("stacking", StackingConfig, _stacking_presets())


@dataclass(frozen=True)
class StackingStudiesConfig:
    """Notebook 04's studies of trained block-stacking policies (``osil.stacking.reports``):
    ensembles (Table 5), relabellings (Table 6), one execution watched (Figures 4, 8-11),
    rollout videos. Training and the main evaluation come from the ``stacking`` config of
    ``stacking_scale``; nothing here changes a policy."""

    stacking_scale: str = "small"
    """Scale of the ``stacking`` config whose trained policies (and main evaluation) are
    studied."""
    method: str = "dagger"
    """The policy studied (the paper: DAGGER on the full demonstration)."""
    ensemble_sizes: tuple[int, ...] = (1, 2, 5, 10, 20)
    """Downsampled copies of the demonstration per ensemble (Table 5); the main evaluation's
    size is read from its cached rows."""
    ensemble_min_episodes_per_cell: int = 30
    """Episodes per number of stages (training and test tasks pooled, as in Table 5) of each
    ensemble size: the first ones of the main evaluation's, the same for every size
    (paired)."""
    relabel_layout: str = "abcd"
    """The training task whose relabellings are evaluated (Table 6: the 24 of ``abcd``)."""
    relabel_demos_per_task: int = 10
    """New demonstrations collected per relabelling to condition on."""
    relabel_episodes_per_task: int = 30
    """Evaluation episodes per relabelling (episode e conditions on demonstration e mod n)."""
    attention_layout: str | None = "ab cde fg hij"
    """The task of the watched execution (Figures 4, 8-11: a test task of the default split);
    None: the first test task of the data."""
    attention_episode: int = 0
    """Which of the main evaluation's episodes of that task is watched (its initial state and
    conditioning demonstration)."""
    videos: bool = True
    """Write MP4 rollout videos (a success and one per failure class found)."""
    video_height: int = 180
    """Height in pixels of each half of a video (the width is 4/3 of it)."""
    video_fps: int = 25
    """Frames per second of the videos (the control rate is 25 Hz: real time)."""

    def __post_init__(self):
        from osil.stacking.methods import METHODS
        from osil.stacking.world.layouts import Layout, LayoutError

        choice_field(self, "stacking_scale", SCALES)
        choice_field(self, "method", tuple(METHODS))
        tuple_field(self, "ensemble_sizes", positive_int, "ensemble sizes", unique=True)
        int_field(self, "ensemble_min_episodes_per_cell", 1)
        for name in ("relabel_layout", "attention_layout"):
            value = getattr(self, name)
            if value is None and name == "attention_layout":
                continue
            try:
                Layout.parse(value)
            except (LayoutError, TypeError, AttributeError) as e:
                raise ValueError(f"{field_label(self, name)}: {value!r} is not a layout ({e}); "
                                 "write towers top block first, e.g. 'ab cde'") from None
        if Layout.parse(self.relabel_layout).num_blocks > 6:
            raise ValueError(f"{field_label(self, 'relabel_layout')}: {self.relabel_layout!r} has "
                             "more than 6 blocks, so more than 720 relabellings; pick a "
                             "smaller task")
        int_field(self, "relabel_demos_per_task", 1)
        int_field(self, "relabel_episodes_per_task", 1)
        int_field(self, "attention_episode", 0)
        bool_field(self, "videos")
        int_field(self, "video_height", 48)
        int_field(self, "video_fps", 1)


def _stacking_studies_presets() -> dict[str, StackingStudiesConfig]:
    small = StackingStudiesConfig()
    ci = dataclasses.replace(
        small, stacking_scale="ci", ensemble_sizes=(1, 2), ensemble_min_episodes_per_cell=2,
        relabel_layout="ab c", relabel_demos_per_task=1, relabel_episodes_per_task=1,
        attention_layout=None, video_height=72,
    )
    paper = dataclasses.replace(
        small, stacking_scale="paper", ensemble_min_episodes_per_cell=100,
        relabel_episodes_per_task=100,
    )
    return {"ci": ci, "small": small, "paper": paper}


register("stacking_studies", StackingStudiesConfig, _stacking_studies_presets())
