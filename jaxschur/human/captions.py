"""Caption templates for the motion synthesiser: true, varied text built from an action's parameters.

Follows HumanML3D's caption style (third person, present tense, "a person ..."; several captions per
clip) and its ordered composition ("a person walks forward, then waves with the left hand"). Every
action has at least three verb-phrase templates; the slots are filled from the parameters the motion
was generated with (side, direction, repetitions, speed), so the text is true of the motion. A phrase
names what the body does and never the synthesiser's infeasibility tags: those are for scoring the
curation step and are never shown to the models.

`describe(segments, rng, count)` is the entry point; `PHRASES` and `KEYWORDS` are public so tests can
check every template (each contains one of its action's keywords, and the side or direction word
whenever the action has one).
"""

from __future__ import annotations

import numpy as np

SUBJECTS = ("a person", "someone", "the person", "a human", "a figure")
TIMES = {
    1: "once",
    2: "twice",
    3: "three times",
    4: "four times",
    5: "five times",
    6: "six times",
    7: "seven times",
    8: "eight times",
    9: "nine times",
    10: "ten times",
}
NUMBER = {1: "one", 2: "two", 3: "three", 4: "four", 5: "five", 6: "six", 7: "seven", 8: "eight", 9: "nine", 10: "ten"}

# Verb phrases, third person singular. Keys are action names, or "name:direction" where the wording
# depends on the direction. Slots: {adv} speed adverb with its leading space (or empty), {times}
# " twice" etc. (or empty), {n} a number word, {hand}/{arm}/{leg}/{foot} with their article ("the
# left hand", "both hands"), {side}/{other} bare side words, {dir} a direction word.
PHRASES: dict[str, tuple[str, ...]] = {
    # locomotion
    "walk": (
        "walks forward{adv}",
        "walks straight ahead{adv}",
        "takes a walk forward{adv}",
        "moves forward at a walk{adv}",
    ),
    "jog": (
        "jogs forward{adv}",
        "jogs straight ahead{adv}",
        "goes for a short jog{adv}",
        "jogs in a straight line{adv}",
    ),
    "run": (
        "runs forward{adv}",
        "runs straight ahead{adv}",
        "breaks into a run{adv}",
        "runs in a straight line{adv}",
    ),
    "walk_backwards": (
        "walks backwards{adv}",
        "walks in reverse{adv}",
        "backs up, walking backwards{adv}",
        "takes several steps backwards{adv}",
    ),
    "sidestep": (
        "sidesteps to the {dir}{adv}",
        "shuffles sideways to the {dir}{adv}",
        "steps sideways to the {dir}{adv}",
        "moves to the {dir} with side steps{adv}",
    ),
    "turn_in_place": ("turns {turn}", "turns {turn} on the spot", "makes {turn2}", "does {turn2} in place"),
    "walk_circle": (
        "walks in a circle to the {dir}{adv}",
        "walks around in a {clock} circle{adv}",
        "walks a full circle, turning {dir}{adv}",
        "circles to the {dir} while walking{adv}",
    ),
    "march:in place": (
        "marches in place{adv}",
        "marches on the spot, lifting the knees high{adv}",
        "does a march in place with high knees{adv}",
    ),
    "march:forward": (
        "marches forward{adv}",
        "marches ahead, lifting the knees high{adv}",
        "does a march forward with high knees{adv}",
    ),
    "crouch_walk": (
        "walks forward in a crouch{adv}",
        "sneaks forward crouched low{adv}",
        "crouches and walks forward{adv}",
        "moves forward in a crouched position{adv}",
    ),
    "hop:in place": (
        "hops on the {side} leg{times}",
        "hops in place on {foot}{times}",
        "hops on one leg, the {side} one{times}",
    ),
    "hop:forward": (
        "hops forward on the {side} leg",
        "hops ahead on {foot}",
        "hops forward on one leg, the {side} one",
    ),
    "skip": ("skips forward{adv}", "skips along{adv}", "skips ahead{adv}", "moves forward with a skip{adv}"),
    "tiptoe": (
        "walks forward on tiptoes{adv}",
        "tiptoes forward{adv}",
        "walks on the tips of the toes{adv}",
        "sneaks forward on tiptoe{adv}",
    ),
    "step:forward": ("takes {steps} forward", "steps forward", "moves {steps} forward"),
    "step:backward": ("takes {steps} back", "steps backwards", "moves {steps} back"),
    "step:left": ("takes {steps} to the left", "steps to the left", "moves {steps} to the left"),
    "step:right": ("takes {steps} to the right", "steps to the right", "moves {steps} to the right"),
    # whole body
    "squat": (
        "squats{times}",
        "does {squats}",
        "bends the knees and squats down{times}",
        "squats down and stands back up{times}",
    ),
    "lunge": (
        "lunges forward with {leg}{times}",
        "steps into a lunge with {leg} in front{times}",
        "does {lunges} with the {side} leg forward",
        "lunges on {leg}{times}",
    ),
    "jump_in_place": (
        "jumps in place{times}",
        "jumps up and down{times}",
        "jumps straight up{times}",
        "does {jumps} in place",
    ),
    "jump_forward": (
        "jumps forward{times}",
        "leaps forward with both feet{times}",
        "jumps ahead{times}",
        "does {jumps} forward",
    ),
    "jumping_jacks": (
        "does {n} jumping jacks",
        "does jumping jacks{adv}",
        "performs {n} jumping jacks{adv}",
        "does a set of jumping jacks",
    ),
    "bow": ("bows{times}", "takes a bow{times}", "bows forward at the waist{times}", "bends forward in a bow{times}"),
    "kneel": (
        "kneels down on the {side} knee and gets back up",
        "goes down on one knee, the {side} one, and rises again",
        "drops to the {side} knee and stands up again",
        "kneels on the {side} knee for a moment",
    ),
    "kick:forward": (
        "kicks forward with {leg}{times}",
        "does a front kick with {leg}{times}",
        "kicks {foot} out in front{times}",
    ),
    "kick:side": (
        "kicks to the side with {leg}{times}",
        "does a side kick with {leg}{times}",
        "kicks {foot} out sideways{times}",
    ),
    "spin": (
        "spins around to the {dir}{times}",
        "spins in place to the {dir}{times}",
        "does a quick spin to the {dir}{times}",
        "twirls around to the {dir}{times}",
    ),
    "balance:forward": (
        "balances on the {side} leg with the {other} knee raised",
        "stands on one leg, the {side} one, knee up",
        "lifts the {other} knee and balances on the {side} foot",
    ),
    "balance:back": (
        "balances on the {side} leg with the {other} foot raised behind",
        "stands on one leg, the {side} one",
        "lifts the {other} foot behind and balances on the {side} leg",
    ),
    "stretch:up": (
        "stretches both arms overhead{times}",
        "reaches up and stretches{times}",
        "does an overhead stretch{times}",
    ),
    "stretch:side": (
        "stretches to the {side} with arms raised{times}",
        "bends to the {side} in a side stretch{times}",
        "does a side stretch to the {side}{times}",
    ),
    "twist": (
        "twists the torso from side to side{times}",
        "rotates the upper body left and right{times}",
        "does torso twists{adv}",
        "twists the upper body side to side{adv}",
    ),
    "toe_touch": (
        "bends down and touches the toes{times}",
        "bends forward to touch the toes{times}",
        "reaches down toward the toes{times}",
    ),
    "calf_raise": (
        "rises up on the toes{times}",
        "does calf raises{adv}",
        "lifts the heels and rises onto the toes{times}",
        "goes up on tiptoe{times}",
    ),
    "lean": (
        "leans to the {dir}{times}",
        "tilts the body to the {dir}{times}",
        "leans the upper body to the {dir}{times}",
    ),
    "stomp": ("stomps {foot}{times}", "stamps {foot} on the ground{times}", "stomps with {foot}{times}"),
    # arms
    "wave": (
        "waves with {hand}{adv}",
        "waves {hand}{adv}",
        "raises {arm} and waves{adv}",
        "gives a wave with {hand}{adv}",
    ),
    "raise_arm:up": ("raises {arm} up{times}", "lifts {arm} overhead{times}", "puts {arm} up in the air{times}"),
    "raise_arm:forward": (
        "raises {arm} in front{times}",
        "lifts {arm} straight forward{times}",
        "holds {arm} out in front{times}",
    ),
    "raise_arm:sideways": (
        "raises {arm} out to the side{times}",
        "lifts {arm} sideways{times}",
        "holds {arm} out to the side{times}",
    ),
    "raise_arms:up": (
        "raises both arms up{times}",
        "lifts both arms overhead{times}",
        "puts both arms up in the air{times}",
    ),
    "raise_arms:forward": (
        "raises both arms in front{times}",
        "lifts both arms straight forward{times}",
        "holds both arms out in front{times}",
    ),
    "raise_arms:sideways": (
        "raises both arms out to the sides{times}",
        "lifts both arms sideways{times}",
        "holds both arms out to the sides{times}",
    ),
    "clap": ("claps{times}", "claps the hands{times}", "claps hands together{times}", "applauds, clapping{times}"),
    "punch": (
        "punches with {hand}{times}",
        "punches forward with {hand}{times}",
        "throws punches with {hand}",
        "jabs forward with {hand}{times}",
    ),
    "point:forward": (
        "points forward with {hand}",
        "points straight ahead with {hand}",
        "extends {arm} and points forward",
    ),
    "point:up": ("points up with {hand}", "points upward with {hand}", "extends {arm} and points up"),
    "point:side": (
        "points to the {side} with {hand}",
        "points off to the {side} with {hand}",
        "extends {arm} and points to the {side}",
    ),
    "reach:forward": (
        "reaches forward with {hand}{times}",
        "reaches out in front with {hand}{times}",
        "stretches {arm} forward to reach{times}",
    ),
    "reach:up": (
        "reaches up with {hand}{times}",
        "reaches overhead with {hand}{times}",
        "stretches {arm} up to reach{times}",
    ),
    "reach:down": (
        "reaches down with {hand}{times}",
        "bends and reaches down with {hand}{times}",
        "reaches toward the floor with {hand}{times}",
    ),
    "arm_circles": (
        "makes {dir} circles with {arm}{adv}",
        "circles {arm} {dir}{adv}",
        "does {dir} arm circles with {arm}{adv}",
    ),
    "shrug": ("shrugs{times}", "shrugs the shoulders{times}", "raises the shoulders in a shrug{times}"),
    "conduct": (
        "conducts with {hand}{adv}",
        "waves {arm} like a conductor{adv}",
        "conducts an imaginary orchestra with {hand}{adv}",
        "beats time with {hand} like a conductor{adv}",
    ),
    "throw": (
        "throws an imaginary ball with {hand}{times}",
        "makes a throwing motion with {arm}{times}",
        "throws overhand with {hand}{times}",
    ),
    "cross_arms": ("crosses the arms", "folds the arms across the chest", "crosses both arms in front of the chest"),
    "salute": ("salutes with {hand}", "gives a salute with {hand}", "raises {hand} to the forehead in a salute"),
    "flap_arms": (
        "flaps the arms{times}",
        "flaps both arms like wings{adv}",
        "flaps the arms up and down{adv}",
        "flaps the arms like a bird{adv}",
    ),
    "hands_on_hips": (
        "puts the hands on the hips",
        "stands with the hands on the hips",
        "places both hands on the hips",
    ),
    "look_around": (
        "looks to the {dir} and back to the {odir}",
        "looks around, first to the {dir}",
        "turns the head to look {dir} and {odir}",
    ),
    # motions only infeasible clips contain (sitting and lying on objects that are not there, stairs that are not there)
    "sit_down:stay": ("sits down", "takes a seat", "lowers into a seated position"),
    "sit_down:stand": ("sits down and stands back up", "takes a seat and gets up again", "sits down and rises again"),
    "lie_down": ("lies down on the back", "lies down", "reclines flat on the back"),
    "climb_stairs": (
        "walks up the stairs{adv}",
        "climbs up some stairs{adv}",
        "goes up a flight of stairs{adv}",
        "climbs {n} steps up{adv}",
    ),
}

# One of these appears in every phrase of the action (tests check it; the captioner can be scored on it).
KEYWORDS: dict[str, tuple[str, ...]] = {
    "walk": ("walk",),
    "jog": ("jog",),
    "run": ("run",),
    "walk_backwards": ("backward", "reverse"),
    "sidestep": ("side", "sideways"),
    "turn_in_place": ("turn",),
    "walk_circle": ("circle",),
    "march": ("march",),
    "crouch_walk": ("crouch",),
    "hop": ("hop",),
    "skip": ("skip",),
    "tiptoe": ("tiptoe", "toes"),
    "step": ("step",),
    "squat": ("squat",),
    "lunge": ("lunge",),
    "jump_in_place": ("jump",),
    "jump_forward": ("jump", "leap"),
    "jumping_jacks": ("jumping jack",),
    "bow": ("bow",),
    "kneel": ("knee",),
    "kick": ("kick",),
    "spin": ("spin", "twirl"),
    "balance": ("one leg", "balance"),
    "stretch": ("stretch",),
    "twist": ("twist", "rotate"),
    "toe_touch": ("toes",),
    "calf_raise": ("toe", "calf"),
    "lean": ("lean", "tilt"),
    "stomp": ("stomp", "stamp"),
    "wave": ("wave",),
    "raise_arm": ("raise", "lift", "hold", "put"),
    "raise_arms": ("raise", "lift", "hold", "put"),
    "clap": ("clap",),
    "punch": ("punch", "jab"),
    "point": ("point",),
    "reach": ("reach",),
    "arm_circles": ("circle",),
    "shrug": ("shrug",),
    "conduct": ("conduct",),
    "throw": ("throw",),
    "cross_arms": ("cross", "fold"),
    "salute": ("salute",),
    "flap_arms": ("flap",),
    "hands_on_hips": ("hips",),
    "look_around": ("look",),
    "sit_down": ("sit", "seat"),
    "lie_down": ("lie", "recline"),
    "climb_stairs": ("stairs", "steps"),
}

# Words that state a direction: a caption of a "left" action says one of them.
DIRECTION_WORDS = {"left": ("left", "counterclockwise"), "right": ("right", "clockwise")}

_TURN = {
    90: ("90 degrees to the {dir}", "a quarter turn to the {dir}"),
    180: ("around to the {dir}", "a half turn to the {dir}"),
    360: ("all the way around to the {dir}", "a full turn to the {dir}"),
}
_OTHER = {"left": "right", "right": "left"}


def templates(name: str, direction: str = "none") -> tuple[str, ...]:
    """The phrase templates of an action with this direction."""
    return PHRASES.get(f"{name}:{direction}") or PHRASES[name]


def fields(seg, rng: np.random.Generator) -> dict[str, str]:
    """Slot values for one action segment (an object with name, speed, amplitude, direction, side, reps, value)."""
    side, reps = seg.side, int(seg.reps)
    if seg.speed < 0.85:
        adv = str(rng.choice([" slowly", " at a slow pace", " slowly and steadily"]))
    elif seg.speed > 1.2:
        adv = str(rng.choice([" quickly", " fast", " at a quick pace"]))
    else:
        adv = ""
    both = side == "both"
    art = "both" if both else f"the {side}"
    f = {
        "adv": adv,
        "times": f" {TIMES.get(reps, f'{reps} times')}" if reps > 1 else str(rng.choice(["", " once"])),
        "n": NUMBER.get(reps, str(reps)),
        "side": side,
        "other": _OTHER.get(side, side),
        "hand": f"{art} hand{'s' if both else ''}",
        "arm": f"{art} arm{'s' if both else ''}",
        "leg": f"{art} leg{'s' if both else ''}",
        "foot": f"{art} f{'ee' if both else 'oo'}t",
        "dir": seg.direction,
        "odir": _OTHER.get(seg.direction, seg.direction),
        "clock": "counterclockwise" if seg.direction == "left" else "clockwise",
    }
    plural = {
        "steps": ("a step", "steps"),
        "squats": ("a squat", "squats"),
        "lunges": ("a lunge", "lunges"),
        "jumps": ("a jump", "jumps"),
    }
    for key, (one, many) in plural.items():
        f[key] = one if reps == 1 else f"{f['n']} {many}"
    if seg.name == "turn_in_place":
        a, b = _TURN[int(round(seg.value))]
        f["turn"], f["turn2"] = a.format(dir=seg.direction), b.format(dir=seg.direction)
    return f


def phrase(seg, rng: np.random.Generator, avoid=()) -> tuple[str, int]:
    """(verb phrase, template index) for one segment; templates in `avoid` are used only if all are."""
    options = templates(seg.name, seg.direction)
    order = rng.permutation(len(options))
    fresh = [i for i in order if i not in avoid]
    i = int((fresh or order)[0])
    return " ".join(options[i].format(**fields(seg, rng)).split()), i


def compose(phrases: list[str], rng: np.random.Generator) -> str:
    """One sentence: a subject and the phrases in order, joined by "then"."""
    subject = str(rng.choice(SUBJECTS))
    if len(phrases) == 1:
        text = f"{subject} {phrases[0]}"
    else:
        style = int(rng.integers(3))
        head = f"{subject} first {phrases[0]}" if style == 1 else f"{subject} {phrases[0]}"
        joins = [", then " if (style != 2 or i < len(phrases) - 2) else " and then " for i in range(len(phrases) - 1)]
        text = head + "".join(j + p for j, p in zip(joins, phrases[1:]))
    return text[0].upper() + text[1:] + "."


def describe(segments, rng: np.random.Generator, count: int = 3) -> tuple[str, ...]:
    """`count` captions of the same ordered action sequence, each worded differently where possible."""
    out: list[str] = []
    used: list[set[int]] = [set() for _ in segments]
    for _ in range(count):
        parts = []
        for k, seg in enumerate(segments):
            text, i = phrase(seg, rng, avoid=used[k])
            used[k].add(i)
            parts.append(text)
        caption = compose(parts, rng)
        if caption not in out:
            out.append(caption)
    return tuple(out)
