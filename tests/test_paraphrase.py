"""Instruction paraphrases (`tether_training.paraphrase`): the training and held-out wordings
never share a held-out word, and word noise edits one non-colour word without ever writing a
held-out one. No processes."""

from __future__ import annotations

import re

import pytest

from tether_training.paraphrase import (
    Paraphraser, WordNoise, held_out_wordings, held_out_words, training_wordings,
)

INSTRUCTIONS = [f"pick up the {c} cube and place it in the grey bin" for c in ("red", "green", "blue")]
TRANSFER = "transfer the red cube to the green square on the left side of the table"  # ALOHA


def _words(text: str) -> set[str]:
    return set(re.findall(r"[a-z]+", text.lower()))


def test_held_out_wordings_never_appear_in_training() -> None:
    held = held_out_words()
    assert {"lift", "get", "brick", "box", "kindly"} <= held
    assert {"hand", "shift", "patch", "across"} <= held     # ALOHA's transfer
    assert not held & {"scarlet", "emerald", "azure"}   # colour words are all trained
    for ins in INSTRUCTIONS + [TRANSFER]:
        train, test = training_wordings(ins), held_out_wordings(ins)
        assert len(train) > 50 and len(test) > 50
        assert not set(train) & set(test)
        for w in train:
            assert not _words(w) & held, f"training wording {w!r} uses held-out words"
        for w in test:
            assert _words(w) & held, f"held-out wording {w!r} has no held-out word"
        para = Paraphraser(seed=3)
        drawn = {para(ins) for _ in range(3000)}
        assert drawn <= set(train) and len(drawn) > 0.8 * len(train)
    # The transfer's wordings keep the task's parts: the cube's colour and the green square.
    for w in training_wordings(TRANSFER) + held_out_wordings(TRANSFER):
        assert _words(w) & {"red", "crimson", "scarlet"} and "green" in _words(w), w
        assert not _words(w) & {"bin", "container", "box"}, w
    assert training_wordings(TRANSFER)[0] == TRANSFER
    # What parses as no task passes through.
    assert training_wordings("wave at the camera") == ["wave at the camera"]
    assert held_out_wordings("wave at the camera") == []


def test_word_noise_edits_one_word_keeps_the_colour_and_never_writes_a_held_out_word() -> None:
    held = held_out_words()
    noise = WordNoise(seed=4, p=0.5)
    ins = INSTRUCTIONS[1]
    out = [noise(ins) for _ in range(4000)]
    edited = [w for w in out if w != ins]
    assert 0.45 < len(edited) / len(out) < 0.55
    n = len(ins.split())
    assert {len(w.split()) - n for w in edited} == {-1, 0, 1}, "insert, replace and drop"
    for w in edited:
        assert "green" in w.split(), f"{w!r} lost the colour word"
        assert not _words(w) & held, f"{w!r} spells a held-out word"
    made_up = [w for w in edited if len(w.split()) >= n]
    assert len(set(made_up)) > 0.9 * len(made_up), "made-up words vary"
    assert WordNoise(seed=4, p=0.0)(ins) == ins
    a, b = WordNoise(seed=9, p=1.0), WordNoise(seed=9, p=1.0)
    assert [a(ins) for _ in range(5)] == [b(ins) for _ in range(5)], "seeded"
    with pytest.raises(ValueError, match="word noise"):
        WordNoise(seed=0, p=1.5)
    # training prompts get it after the paraphrase; validation prompts never do
    from tether_training.dataset import PromptFields
    from tether_training.train import Augmenter, TrainConfig, TrainError

    pf = PromptFields("robot_ur5e", ins, 100, 30, "front")
    on = Augmenter(TrainConfig(episodes=("x",), out="y", word_noise=1.0), seed=0)
    off = Augmenter(TrainConfig(episodes=("x",), out="y"), seed=0)
    plain = set(training_wordings(ins))
    for _ in range(50):   # the same seed draws the same paraphrase; the noise edits it
        para, noisy = off.prompt(pf).instruction, on.prompt(pf).instruction
        assert para in plain and noisy != para
        assert _words(noisy) & {"green", "lime", "emerald"}, noisy
    assert on.prompt(pf, train=False).instruction == ins
    with pytest.raises(TrainError, match="word_noise"):
        TrainConfig(episodes=("x",), out="y", word_noise=1.5)
    # paraphrase_keep 1 keeps the recorded wording (ALOHA's transfer has paraphrases too)
    aloha = PromptFields("robot_aloha", TRANSFER, 100, 50, "front")
    keep = Augmenter(TrainConfig(episodes=("x",), out="y", paraphrase_keep=1.0), seed=0)
    mixed = Augmenter(TrainConfig(episodes=("x",), out="y"), seed=0)
    assert {keep.prompt(aloha).instruction for _ in range(50)} == {TRANSFER}
    assert len({mixed.prompt(aloha).instruction for _ in range(50)}) > 10
    with pytest.raises(TrainError, match="paraphrase_keep"):
        TrainConfig(episodes=("x",), out="y", paraphrase_keep=1.5)
