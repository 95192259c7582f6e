"""The tuning protocol's rounds (docs/learning.md, "Beating the rule"): each round's candidates
(``--set`` overrides on ``configs/<scheme>.toml``), its final seeds and the candidate every other
one is paired against; ``candidate_sets`` spells out what each round ran with, whatever the
configs make default now. Read by ``tuning_protocol.py``, which runs them."""

from __future__ import annotations

# the same candidates for every learning scheme: (name, [--set overrides on its config])
ROUND1 = {  # (the configs as they were when round 1 ran: no teacher)
    "tuned": ['model.prior="none"', 'train.teacher="none"'],
    "prior1": ['model.prior="rule"', "model.prior_weight=1.0", 'train.teacher="none"'],
    "prior3": ['model.prior="rule"', "model.prior_weight=3.0", 'train.teacher="none"'],
}
# round 2: the planner as a teacher (50 of its episodes cloned, then the policy gradient with
# the cloning loss beside it), without and with the rule prior; its 50 episodes come out of the
# 1,000-episode budget (task() trains 25 updates fewer). Rounds 4 on leave teacher_episodes at 0
# (5 % of the budget, as the configs do): those runs train all 500 updates, the 50 on top
TEACHER = ['train.teacher="planner"', "train.teacher_episodes=50", "train.teacher_weight=1.0"]
ROUND2 = ROUND1 | {
    "teach": ['model.prior="none"', *TEACHER],
    "teach3": ['model.prior="rule"', "model.prior_weight=3.0", *TEACHER],
}
# round 3: the quantum actor's named options on top of round 2's choice (teach3, the baseline):
# trainable input and output scaling, data re-uploading (docs/learning.md, "Round 3")
TEACH3 = ROUND2["teach3"]
ROUND3 = {
    "teach3": TEACH3,
    "scale3": [*TEACH3, "model.input_weights=true", "model.output_weights=true"],
    "reup3": [*TEACH3, "model.reupload=2"],
}
# round 4: what the tuned rule (configs/rule.toml) knows, on top of each scheme's config as it is
# (round 3's choice): as the residual policy's prior, as the teacher's base policy, or both
# (docs/learning.md, "Round 4")
# ("default" spelled out: round 3's choice, which the configs held when round 4 ran)
ROUND4 = {
    "default": ['model.prior="rule"', 'model.planner.base="rule"'],
    "prior_best": ['model.prior="rule_tuned"', 'model.planner.base="rule"'],
    "teacher_best": ['model.prior="rule"', 'model.planner.base="rule_tuned"'],
    "best": ['model.prior="rule_tuned"', 'model.planner.base="rule_tuned"'],
}
# round 5: DAgger with the planner (its labels on 25 greedy episodes of the actor's own, spread
# over the run and taken out of the budget) and a sharper prior (prior_weight 6: the sampled
# policy nearer the tuned rule), alone and together, on top of round 4's choice (docs/learning.md,
# "Round 5"); round 4's best spelled out, so the round runs as it ran whatever the configs hold
BEST4 = ['model.prior="rule_tuned"', 'model.planner.base="rule_tuned"', "model.prior_weight=3.0"]
ROUND5 = {
    "best": [*BEST4, "train.teacher_dagger=0"],
    "dagger": [*BEST4, "train.teacher_dagger=25"],
    "sharp": [*BEST4, "train.teacher_dagger=0", "model.prior_weight=6.0"],
    "dagger_sharp": [*BEST4, "train.teacher_dagger=25", "model.prior_weight=6.0"],
}
# round 6: the cloning loss at a temperature (train.teacher_temperature: the policy is the
# teacher's choice distribution to the power T, sharper than it for T > 1; round 5 measured the
# sampled gap as the policy's spread: its logits doubled at evaluation closed most of it), on top
# of round 5's choice (docs/learning.md, "Round 6")
BEST5 = [*BEST4, "train.teacher_dagger=0"]
ROUND6 = {
    "best": [*BEST5, "train.teacher_temperature=1.0"],
    "temp2": [*BEST5, "train.teacher_temperature=2.0"],
    "temp4": [*BEST5, "train.teacher_temperature=4.0"],
}
# round 7: the cloning's pull kept at temperature T (its gradient in the logits is 1/T of the
# plain loss's, so round 6's temp4 pulled the policy a quarter as hard beside the policy
# gradient): teacher_weight T with teacher_temperature T, against round 6's temp2
# (docs/learning.md, "Round 7")
ROUND7 = {
    "temp2": ROUND6["temp2"],
    "temp2w2": [*ROUND6["temp2"], "train.teacher_weight=2.0"],
    "temp4w4": [*ROUND6["temp4"], "train.teacher_weight=4.0"],
}
# round 8: a temperature between round 6's 2 (sampled play a point behind greedy) and 4 (sampled
# level with greedy, greedy play lost), against each scheme's default (docs/learning.md, "Round 8")
ROUND8 = {
    "best": ROUND6["best"],
    "temp2": ROUND6["temp2"],
    "temp3": [*BEST5, "train.teacher_temperature=3.0"],
}
# round 9: a steadier teacher (model.planner.margin: an AMR leaves the base rule's choice only
# for a gain in Q above the margin; at 0 the planner agrees with itself on the same state, other
# sampled futures, 61 % of the time), on top of round 6's choice (docs/learning.md, "Round 9")
ROUND9 = {
    "best": ROUND6["best"],
    "temp2": ROUND6["temp2"],
    "m03": [*ROUND6["temp2"], "model.planner.margin=0.03"],
    "m10": [*ROUND6["temp2"], "model.planner.margin=0.1"],
}
# round 10: a wider margin, and the steadier teacher cloned at temperature 3, against round 9's
# m10 (docs/learning.md, "Round 10")
ROUND10 = {
    "m10": ROUND9["m10"],
    "m20": [*ROUND6["temp2"], "model.planner.margin=0.2"],
    "m10t3": [*ROUND9["m10"], "train.teacher_temperature=3.0"],
}
# round 11: comp1 and comp3 (rounds 4-10 ran proposed and comp2 only) as they are (round 3's
# choice) and at the options rounds 4-9 chose for the other two, m10 (docs/learning.md, "Round 11")
ROUND11 = {
    "asis": [],  # (round 3's options spelled out per scheme: AS_IS11)
    "m10": ROUND9["m10"],
}
AS_IS11 = {
    "comp1": ['model.prior="rule"', "model.prior_weight=3.0"],
    "comp3": ['model.prior="none"'],
}
# round 12: the teacher's Q from 4 sampled futures instead of 2 (its labels' noise halved in
# variance) at round 9's margin, against m10 (docs/learning.md, "Round 12")
ROUND12 = {
    "m10": ROUND9["m10"],
    "m10k4": [*ROUND9["m10"], "model.planner.samples=4"],
}
# round 13: round 10's sharper clone again, chosen on the physics factory's tuning seeds (the
# goal left is sampled play there; docs/learning.md, "Round 13")
ROUND13 = {
    "m10": ROUND9["m10"],
    "m10t3": ROUND10["m10t3"],
}
# round 14: comp1 with proposed's actor (trainable input and output scaling, round 3's choice
# for proposed), so that the two differ in the critic alone (docs/learning.md, "Round 14")
ROUND14 = {
    "m10": ROUND9["m10"],
    "m10s": [*ROUND9["m10"], "model.input_weights=true", "model.output_weights=true"],
}
# round 16: comp3's late drift (round 11's collapsed seed): the update's step for its 41K-parameter
# actor, decayed to 0 over the run or halved, against m10 (docs/learning.md, "Round 16")
ROUND16 = {
    "m10": ROUND9["m10"],
    "m10d": [*ROUND9["m10"], "train.lr_decay=true"],
    "m10h": [*ROUND9["m10"], "train.actor_lr=0.0005"],
}
ROUNDS = {
    1: (ROUND1, (30, 31, 32, 33, 34)),
    2: (ROUND2, (40, 41, 42, 43, 44)),
    3: (ROUND3, (60, 61, 62, 63, 64)),
    4: (ROUND4, (70, 71, 72, 73, 74)),
    5: (ROUND5, (80, 81, 82, 83, 84)),
    6: (ROUND6, (90, 91, 92, 93, 94)),
    7: (ROUND7, (100, 101, 102, 103, 104)),
    8: (ROUND8, (110, 111, 112, 113, 114)),
    9: (ROUND9, (120, 121, 122, 123, 124)),
    10: (ROUND10, (130, 131, 132, 133, 134)),
    # (round 9's final seeds: comp1 and comp3 never ran there, the other schemes did)
    11: (ROUND11, (120, 121, 122, 123, 124)),
    12: (ROUND12, (140, 141, 142, 143, 144)),
    13: (ROUND13, (150, 151, 152, 153, 154)),
    # (round 13's final seeds: comp1 never ran there, proposed did)
    14: (ROUND14, (150, 151, 152, 153, 154)),
    16: (ROUND16, tuple(range(160, 170))),
}
# a round's tuning seeds where they are not 0-2: round 16 looks for a failure one seed in five
# showed, so it tunes on ten
ROUND_TUNING_SEEDS = {16: tuple(range(10))}
# a round's candidate every other one is paired against
BASELINES = {
    3: "teach3",
    4: "default",
    5: "best",
    6: "best",
    7: "temp2",
    9: "temp2",
    10: "m10",
    11: "asis",
    12: "m10",
    13: "m10",
    14: "m10",
    16: "m10",
}
# the quantum actor's options as every round before round 3's choice measured them (off), under
# every candidate of the two quantum schemes, so each round runs as it ran whatever the configs
# make default now
QUANTUM_ACTOR_OFF = ["model.input_weights=false", "model.output_weights=false", "model.reupload=1"]
QUANTUM_ACTORS = ("proposed", "comp1")


def candidate_sets(rnd: int, scheme: str, candidate: str) -> list[str]:
    """The ``--set`` overrides of ``candidate`` (round ``rnd``) on ``configs/<scheme>.toml``."""
    sets = list(ROUNDS[rnd][0][candidate])
    if rnd == 11 and candidate == "asis":  # (so it runs as it ran whatever the configs hold)
        sets = [
            *AS_IS11[scheme],
            'model.planner.base="rule"',
            "model.planner.margin=0.0",
            "train.teacher_temperature=1.0",
        ]
    if rnd <= 9:  # (rounds 1-8 and round 9's defaults ran with a planner taking any gain)
        sets = ["model.planner.margin=0.0", *sets]
    if rnd <= 5:  # (those rounds ran before the cloning loss had a temperature: it was 1)
        sets = ["train.teacher_temperature=1.0", *sets]
    if rnd <= 3:  # (those rounds ran before these options: the teacher's base was the rule)
        sets = ['model.planner.base="rule"', *sets]
        if scheme in QUANTUM_ACTORS:
            sets = [*QUANTUM_ACTOR_OFF, *sets]
    return sets
