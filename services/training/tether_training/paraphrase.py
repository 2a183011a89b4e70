"""Instruction paraphrases composed from parts, with a held-out vocabulary for evaluation.

An instruction is parsed into (task template, colour) and re-rendered from a verb,
a colour synonym, an object noun, a destination phrase, a clause order and a polite prefix.
Every part list is split into TRAIN and HELD_OUT words: training only ever composes TRAIN
parts, so an evaluation wording that contains a HELD_OUT part is one the policy has never
read (tests check that no held-out word can appear in a training wording). There is one
`Template` of parts per task: UR5e's pick-and-place and ALOHA's transfer. Instructions that
parse as neither are passed through unchanged.
"""

from __future__ import annotations

import itertools
import random
import re
from dataclasses import dataclass

# Colour words: the canonical one first. Hue-preserving synonyms only, so that the visual
# grounding of the colour stays the same. No colour word is held out: the tiny preset's language
# tower is trained from scratch on these instructions, so it cannot ground a colour word it has
# never read (a pretrained Qwen-VL could). Unseen wordings vary everything else.
COLOURS_TRAIN: dict[str, tuple[str, ...]] = {
    "red": ("red", "crimson", "scarlet"),
    "green": ("green", "lime", "emerald"),
    "blue": ("blue", "navy", "azure"),
}
COLOURS_HELD_OUT: dict[str, tuple[str, ...]] = {"red": (), "green": (), "blue": ()}
OBJECTS_TRAIN = ("cube", "block")
OBJECTS_HELD_OUT = ("brick",)
POLITE_TRAIN = ("", "please ", "could you ")
POLITE_HELD_OUT = ("kindly ",)


@dataclass(frozen=True)
class Template:
    """One task's instruction parts. A wording is "<polite><verb> the <colour> <object>
    <join><destination>", or with the destination fronted, "<fronted destination>,
    <polite><fronted verb> the <colour> <object>"."""

    name: str
    pattern: re.Pattern       # group 1: the colour word of the object
    verbs: tuple[str, ...]
    verbs_held_out: tuple[str, ...]
    dests: tuple[str, ...]
    dests_held_out: tuple[str, ...]
    fronts: tuple[str, ...]   # "<fronted destination>, <verb>"
    fronts_held_out: tuple[str, ...]
    join: str                 # between the object and the destination

    def train_parts(self) -> tuple[str, ...]:
        return self.verbs + self.dests + self.fronts

    def held_out_parts(self) -> tuple[str, ...]:
        return self.verbs_held_out + self.dests_held_out + self.fronts_held_out


_OBJ = r"\s+the\s+(\w+)\s+(?:cube|block|brick)\b"
# UR5e pick_cube: the named cube into the bin, among distractors.
PICK = Template(
    "pick", re.compile(r"\b(?:pick up|grab|take|lift|get)" + _OBJ, re.I),
    verbs=("pick up", "grab", "take"), verbs_held_out=("lift", "get"),
    dests=("put it in the bin", "place it into the container", "place it in the grey bin"),
    dests_held_out=("drop it in the box",),
    fronts=("into the bin, put", "in the container, place"),
    fronts_held_out=("into the box, drop",), join="and ")
# ALOHA transfer_cube: the cube from the right arm to the left, onto the green square. The
# square's colour word stays: it names the place, not the object.
TRANSFER = Template(
    "transfer", re.compile(r"\b(?:transfer|move|pass|hand over|shift)" + _OBJ, re.I),
    verbs=("transfer", "move", "pass"), verbs_held_out=("hand over", "shift"),
    dests=("to the green square on the left side of the table", "to the green square on the "
           "left", "onto the green square", "to the green target on the left"),
    dests_held_out=("across to the green patch on the left",),
    fronts=("to the green square on the left, move", "onto the green square, transfer"),
    fronts_held_out=("across to the green patch, shift",), join="")
TEMPLATES = (PICK, TRANSFER)


@dataclass(frozen=True)
class Phrase:
    colour: str          # canonical colour key (red, green, blue)
    template: Template


def parse(instruction: str) -> Phrase | None:
    for t in TEMPLATES:
        m = t.pattern.search(instruction)
        if not m:
            continue
        word = m.group(1).lower()
        for key, words in COLOURS_TRAIN.items():
            if word in words or word in COLOURS_HELD_OUT[key]:
                return Phrase(key, t)
    return None


def _render(polite: str, verb: str, colour: str, obj: str, dest: str | None,
            front: str | None, join: str) -> str:
    if front is not None:
        # "into the bin, please put the red cube": the destination is fronted, its verb follows.
        where, fverb = front.split(", ")
        return f"{where}, {polite}{fverb} the {colour} {obj}"
    return f"{polite}{verb} the {colour} {obj} {join}{dest}"


def _wordings(p: Phrase, held_out: bool) -> list[str]:
    """All wordings from TRAIN parts (held_out=False) or the ones that use at least one
    HELD_OUT part (held_out=True), deduplicated, in a fixed order."""
    def parts(train, extra):
        return tuple(train) + (tuple(extra) if held_out else ())

    t = p.template
    colours = parts(COLOURS_TRAIN[p.colour], COLOURS_HELD_OUT[p.colour])
    out: list[str] = []
    held = set(t.held_out_parts()) | set(OBJECTS_HELD_OUT) | set(POLITE_HELD_OUT) | \
        set(COLOURS_HELD_OUT[p.colour])
    for polite, colour, obj in itertools.product(parts(POLITE_TRAIN, POLITE_HELD_OUT), colours,
                                                 parts(OBJECTS_TRAIN, OBJECTS_HELD_OUT)):
        for verb, dest in itertools.product(parts(t.verbs, t.verbs_held_out),
                                            parts(t.dests, t.dests_held_out)):
            used = {polite, colour, obj, verb, dest}
            if held_out == bool(used & held):
                out.append(_render(polite, verb, colour, obj, dest, None, t.join))
        for front in parts(t.fronts, t.fronts_held_out):
            used = {polite, colour, obj, front}
            if held_out == bool(used & held):
                out.append(_render(polite, "", colour, obj, None, front, t.join))
    return list(dict.fromkeys(out))


def training_wordings(instruction: str) -> list[str]:
    """The wordings training may use for this instruction (the original included)."""
    p = parse(instruction)
    if p is None:
        return [instruction]
    return [instruction] + [w for w in _wordings(p, held_out=False) if w != instruction]


def held_out_wordings(instruction: str) -> list[str]:
    """Wordings with at least one held-out part (never seen in training); empty when the
    instruction does not parse."""
    p = parse(instruction)
    return [] if p is None else _wordings(p, held_out=True)


def _tokens(phrases) -> set[str]:
    return {t for ph in phrases for t in re.findall(r"[a-z]+", ph.lower())}


def held_out_words() -> set[str]:
    """Words of the held-out parts (of every template) that no training part of any template
    contains (for the leakage test)."""
    train = _tokens(OBJECTS_TRAIN + POLITE_TRAIN +
                    tuple(w for t in TEMPLATES for w in t.train_parts()) +
                    tuple(w for ws in COLOURS_TRAIN.values() for w in ws))
    held = _tokens(OBJECTS_HELD_OUT + POLITE_HELD_OUT +
                   tuple(w for t in TEMPLATES for w in t.held_out_parts()) +
                   tuple(w for ws in COLOURS_HELD_OUT.values() for w in ws))
    return held - train


class Paraphraser:
    """Seeded augmentation: with probability `p_keep` the recorded instruction, otherwise a
    uniformly drawn training wording."""

    def __init__(self, seed: int, p_keep: float = 0.25) -> None:
        if not 0.0 <= p_keep <= 1.0:
            raise ValueError(f"p_keep={p_keep} outside [0, 1]")
        self._rng = random.Random(seed)
        self.p_keep = p_keep
        self._cache: dict[str, list[str]] = {}

    def __call__(self, instruction: str) -> str:
        ws = self._cache.get(instruction)
        if ws is None:
            ws = self._cache[instruction] = training_wordings(instruction)
        if len(ws) == 1 or self._rng.random() < self.p_keep:
            return instruction
        return self._rng.choice(ws)


class WordNoise:
    """Seeded augmentation for wordings the policy has never read: with probability `p`, one
    edit of the instruction's words other than its colour words. The edit inserts a made-up
    word (3-8 random letters) at a random place, replaces a word with one, or drops a word.
    A from-scratch language tower that has only read a few templates otherwise keys on the
    whole template; an unfamiliar verb or filler word then moves the named cube's binding
    (seen in closed loop, session 9). The made-up words never spell a held-out word, so the
    evaluation's held-out wordings stay unseen."""

    _COLOUR_WORDS = {w for ws in COLOURS_TRAIN.values() for w in ws} | \
        {w for ws in COLOURS_HELD_OUT.values() for w in ws}

    def __init__(self, seed: int, p: float) -> None:
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"word noise p={p} outside [0, 1]")
        self._rng = random.Random(seed)
        self.p = p
        self._banned = held_out_words()

    def word(self) -> str:
        while True:
            w = "".join(self._rng.choice("abcdefghijklmnopqrstuvwxyz")
                        for _ in range(self._rng.randint(3, 8)))
            if w not in self._banned and w not in self._COLOUR_WORDS:
                return w

    def __call__(self, instruction: str) -> str:
        if self.p == 0.0 or self._rng.random() >= self.p:
            return instruction
        words = instruction.split()
        free = [i for i, w in enumerate(words)
                if re.sub(r"[^a-z]", "", w.lower()) not in self._COLOUR_WORDS]
        edit = self._rng.choice(("insert", "replace", "drop") if len(free) > 1 else ("insert",))
        if edit == "insert":
            words.insert(self._rng.randint(0, len(words)), self.word())
        else:
            i = self._rng.choice(free)
            if edit == "replace":
                words[i] = self.word()
            else:
                del words[i]
        return " ".join(words)
