"""Rank candidate instances for each target phrase (fixed, documented weights).

    score = 0.45 * semantic + 0.10 * segmentation + 0.45 * motion

* **semantic** in [0, 1]: CLIP image-text similarity of the candidate's crop and the phrase when a CLIP
  teacher is given (min-max normalised over the candidates of that phrase); otherwise a lexical match of
  phrase and instance name (``lexical_similarity``: the head noun counts 0.6, the modifiers 0.4, a small
  synonym table maps phrase words to simulator names, e.g. "drawer" → "cabinet", "puck" → "obj";
  each unmatched descriptive word of the name costs 0.1).
* **segmentation** in [0, 1]: 1 for the recorded instance segmentation, the SAM 3 score otherwise.
* **motion** in [0, 1]: how far the instance travels while the end effector is near it, full weight
  while the gripper is closed and half while it is open (pushes, drawers), divided by the largest value
  among the candidates (``motion_scores``). Among identical distractors (two black bowls) semantic and
  segmentation scores tie, so the manipulated one wins by motion.

Distinct entities never share an instance: each takes the best candidate not already chosen for an
earlier entity ("both moka pots": the second pot). Where nothing in the phrases tells the targets apart
(every phrase scores the candidates alike: class-agnostic candidates without CLIP), the order of interaction
does: the chosen instances go to the targets in the order the demonstration handled them (``times``), as the
parse lists targets in execution order ("open the top drawer and put the bowl inside": the drawer, then the
bowl).

**Tie-breakers** (``Looks``, ``word_scores``): where the chosen candidate and another one no other target took
score within ``TIE`` of each other (relative) and the hand moved both, the phrase's own words decide: colour
words against the candidate's mean colour ("black bowl", "yellow and white mug"), size words against the area
it shows in square metres ("the big bowl"), spatial words against its world position in the robot's frame
("top drawer": highest; "left": +y, the robot's left; "front": +x, away from the robot's base). Relations to
other objects ("the bowl between the plate and the ramekin") need those objects named, which class-agnostic
candidates are not: they are left to CLIP / SAM 3 when configured. (First written as any candidate within
0.05 of the chosen one's score, the rule took "bottom drawer" to objects the hand never touched in 5 of 10
held-out LIBERO-10 demos, and then, relative and among moved objects, overrode the order of handling in 2:
interaction cues come first.)
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

WEIGHTS = {"semantic": 0.45, "segmentation": 0.10, "motion": 0.45}
NEAR_M = 0.15  # end effector within this distance (m) of the instance counts as "near"
OPEN_WEIGHT = 0.5  # motion while the gripper is open counts half

# phrase word -> words that may stand for it in simulator instance names
SYNONYMS: dict[str, tuple[str, ...]] = {
    "drawer": ("cabinet", "drawer"), "cupboard": ("cabinet",), "door": ("door", "cabinet", "microwave"),
    "stove": ("stove", "burner", "knob"), "burner": ("stove",), "cooker": ("stove",), "oven": ("stove",),
    "pot": ("pot", "moka"), "pan": ("frypan", "pan"), "frying": ("frypan",), "fry": ("frypan",),
    "mug": ("mug", "cup"), "cup": ("cup", "mug"), "white": ("white", "porcelain"),
    "cookie": ("cookies",), "cookies": ("cookies",), "soup": ("soup",), "sauce": ("sauce",),
    "rack": ("rack",), "shelf": ("shelf", "cabinet"), "caddy": ("caddy",), "tray": ("tray",),
    "puck": ("obj", "puck"), "block": ("obj", "block", "cube"), "cube": ("obj", "cube"), "object": ("obj",),
    "ball": ("ball", "bsktball", "obj"), "peg": ("peg", "obj"), "nut": ("nut", "obj", "asmbly"),
    "button": ("button", "btn", "box"), "handle": ("handle",), "lever": ("lever",), "faucet": ("faucet",),
    "window": ("window",), "lid": ("lid", "cap"), "bin": ("bin",), "basket": ("basket",),
    "bottle": ("bottle",), "dressing": ("dressing",), "juice": ("juice",), "bowl": ("bowl",),
    "plate": ("plate",), "book": ("book",), "microwave": ("microwave",), "ketchup": ("ketchup",),
}
TIE = 0.1  # total scores within this share of the chosen one's are a tie the phrase's words may break
WORD_MARGIN = 0.1  # ... when the other candidate fits those words this much better (scores in [0, 1])
HUES = {"red": 0.0, "orange": 30.0, "yellow": 55.0, "green": 120.0, "blue": 220.0, "purple": 275.0,
        "violet": 275.0, "pink": 330.0, "brown": 25.0}  # degrees
SIZE_WORDS = {"big": 1, "bigger": 1, "large": 1, "larger": 1, "tall": 1, "taller": 1, "huge": 1,
              "small": -1, "smaller": -1, "little": -1, "tiny": -1, "short": -1}
SPATIAL_WORDS = {"left": (1, 1), "right": (1, -1), "front": (0, 1), "back": (0, -1), "rear": (0, -1),
                 "top": (2, 1), "upper": (2, 1), "highest": (2, 1), "bottom": (2, -1), "lower": (2, -1),
                 "lowest": (2, -1)}  # word -> (world axis, sign) in the robot's frame
GENERIC_HEADS = {"box", "bottle", "can", "carton", "jar", "pack", "packet", "container", "package", "object",
                 "thing", "item", "tin", "bag"}  # "cream cheese box": the modifier names the object
NAME_STOP = {"obj", "link", "body", "main", "base", "new", "libero", "akita", "bigger", "glazed", "rim",
             "chefmate", "flat", "geom", "g"}


def name_tokens(name: str) -> list[str]:
    """'akita_black_bowl_1' -> ['akita', 'black', 'bowl']."""
    return [t for t in re.split(r"[^a-z]+", name.lower()) if t]


def lexical_similarity(phrase: str, name: str) -> float:
    """Match of a target phrase and an instance name in [0, 1] (see the module docstring)."""
    words = [w for w in re.split(r"[^a-z]+", phrase.lower()) if w and w != "and"]
    if not words:
        return 0.0
    toks = name_tokens(name)
    if not toks:
        return 0.0

    def hit(w: str) -> str | None:
        for cand in (w, w.rstrip("s"), *SYNONYMS.get(w, ())):
            for t in toks:
                if t == cand or (len(cand) >= 4 and (t.startswith(cand) or cand.startswith(t) and len(t) >= 4)):
                    return t
        return None

    head, mods = words[-1], words[:-1]
    used: set[str] = set()
    score = 0.0
    h = hit(head)
    if h is not None:
        score += 0.6 if h == head or h == head.rstrip("s") else 0.5
        used.add(h)
    elif head in GENERIC_HEADS and mods and hit(mods[-1]) is not None:
        score += 0.48
        used.add(hit(mods[-1]))  # type: ignore[arg-type]
    if mods:
        m_hits = [hit(m) for m in mods]
        score += 0.4 * sum(x is not None for x in m_hits) / len(mods)
        used.update(x for x in m_hits if x)
    elif h is not None:
        score += 0.4
    extra = [t for t in toks if t not in used and t not in NAME_STOP]
    score -= 0.1 * len(extra)
    return float(np.clip(score, 0.0, 1.0))


def motion_scores(positions: np.ndarray, valid: np.ndarray, ee: np.ndarray | None,
                  closed: np.ndarray | None, near_m: float = NEAR_M, near: np.ndarray | None = None) -> np.ndarray:
    """Per-candidate motion cue in [0, 1].

    positions [C, T, 3] candidate positions per frame (world metres, or any common unit when ``ee`` is None),
    valid [C, T] where the position is known, ee [T, 3] end-effector positions (None: no proximity gate),
    closed [T] bool gripper closed (None: all steps count fully), near [C, T] bool: the end effector is near
    the candidate (overrides the distance of ``ee`` to ``positions``).
    """
    C, T = positions.shape[:2]
    raw = np.zeros(C)
    if T < 2:
        return raw
    w = np.ones(T - 1) if closed is None else np.where(np.asarray(closed[1:], bool), 1.0, OPEN_WEIGHT)
    for c in range(C):
        ok = valid[c, 1:] & valid[c, :-1]
        step = np.linalg.norm(positions[c, 1:] - positions[c, :-1], axis=-1)
        gate = np.ones(T - 1, bool)
        if near is not None:
            gate = near[c, 1:] | near[c, :-1]
        elif ee is not None:
            gate = np.linalg.norm(positions[c, 1:] - ee[1:], axis=-1) < near_m
            gate |= np.linalg.norm(positions[c, :-1] - ee[:-1], axis=-1) < near_m
        raw[c] = float((step * w * gate * ok).sum())
    top = raw.max()
    return raw / top if top > 1e-6 else np.zeros(C)


@dataclass
class Looks:
    """What a phrase's colour, size and spatial words are checked against, per candidate."""

    rgb: np.ndarray  # [C, 3] mean colour of its pixels, in [0, 1]
    area: np.ndarray  # [C] the area it shows (m², NaN without depth)
    position: np.ndarray  # [C, 3] world position (NaN without depth)


def _colour_fit(word: str, rgb: np.ndarray) -> float:
    """How well a mean colour [3] in [0, 1] fits a colour word, in [0, 1]."""
    import colorsys

    h, s, v = colorsys.rgb_to_hsv(*map(float, rgb))
    if word == "black":
        return 1.0 - v
    if word == "white":
        return (1.0 - s) * v
    if word in ("grey", "gray", "silver"):
        return (1.0 - s) * (1.0 - abs(2.0 * v - 1.0))
    dh = np.deg2rad(h * 360.0 - HUES[word])
    fit = s * (0.5 + 0.5 * np.cos(dh))
    return float(fit * ((1.0 - v) if word == "brown" else min(1.0, 2.0 * v)))


def word_scores(phrase: str, looks: Looks, idx: list[int]) -> tuple[np.ndarray | None, list[str]]:
    """How well candidates ``idx`` fit the phrase's colour, size and spatial words: the mean over those words
    of a [0, 1] fit each (sizes and positions min-max over ``idx``), and the words used; (None, []) when the
    phrase has none that the candidates can be checked against."""
    words = [w for w in re.split(r"[^a-z]+", phrase.lower()) if w]
    parts, used = [], []
    for w in words:
        if w in HUES or w in ("black", "white", "grey", "gray", "silver"):
            parts.append(np.array([_colour_fit(w, looks.rgb[i]) for i in idx]))
        elif w in SIZE_WORDS or w in SPATIAL_WORDS:
            if w in SIZE_WORDS:
                x = SIZE_WORDS[w] * np.asarray(looks.area, float)[idx]
            else:
                axis, sign = SPATIAL_WORDS[w]
                x = sign * np.asarray(looks.position, float)[idx, axis]
            if not np.isfinite(x).all():
                continue
            span = x.max() - x.min()
            parts.append((x - x.min()) / span if span > 1e-9 else np.full(len(idx), 0.5))
        else:
            continue
        used.append(w)
    return (np.mean(parts, axis=0), used) if parts else (None, [])


def _break_ties(out: list[Ranked], entities: list[int], looks: Looks, instance_ids: list[int]) -> None:
    """Where the chosen candidate and a candidate no other target took tie (``TIE``) and both moved with the
    hand (motion > 0), the one that fits the phrase's colour, size and spatial words by ``WORD_MARGIN`` better
    is chosen; never where the order of handling chose (``_order_by_interaction``)."""
    col = {int(i): c for c, i in enumerate(instance_ids)}
    firsts: dict[int, Ranked] = {}
    for r, ent in zip(out, entities, strict=True):
        firsts.setdefault(ent, r)
    for r in firsts.values():
        if r.chosen is None or r.by_interaction:
            continue
        taken = {x.chosen for x in firsts.values() if x is not r}
        best = next(s for s in r.scores if s["instance"] == r.chosen)
        tied = [r.chosen] + [s["instance"] for s in r.scores if s["instance"] != r.chosen and s["motion"] > 0
                             and s["instance"] not in taken and best["score"] - s["score"] <= TIE * best["score"]]
        if len(tied) < 2 or best["motion"] <= 0:
            continue
        fit, used = word_scores(r.phrase, looks, [col[i] for i in tied])
        if fit is None:
            continue
        k = int(np.argmax(fit))
        if k == 0 or fit[k] - fit[0] < WORD_MARGIN:
            continue
        new = next(s for s in r.scores if s["instance"] == tied[k])
        r.why = (f"{new['name']}: ties {best['name']} (score {new['score']:.3f} vs {best['score']:.3f}); "
                 f"the phrase's {', '.join(repr(w) for w in used)} fit it better ({fit[k]:.2f} vs {fit[0]:.2f})")
        r.chosen = tied[k]


@dataclass
class Ranked:
    """The ranking of one phrase: candidates best first, with their score parts."""

    phrase: str
    scores: list[dict] = field(default_factory=list)  # {instance, name, score, semantic, segmentation, motion}
    chosen: int | None = None  # instance id
    why: str = ""
    by_interaction: bool = False  # chosen by the order the demo handled the targets (no tie-breaker then)


def rank(phrases: list[str], entities: list[int], names: list[str], instance_ids: list[int],
         seg_scores: np.ndarray, motion: np.ndarray, semantic: np.ndarray | None = None,
         times: np.ndarray | None = None, handled: list[int] | None = None,
         looks: Looks | None = None) -> list[Ranked]:
    """Choose one candidate instance per target.

    names / instance_ids / seg_scores [C] / motion [C] describe the candidates; ``semantic`` [P, C] replaces
    the lexical match (e.g. CLIP similarities); ``times`` [C]: when the demonstration handled each candidate
    (NaN: never); ``handled``: the instances the gripper held, one per closed spell, in order. When the
    phrases cannot tell the candidates apart, N targets take the last N distinct objects handled (an
    instruction's targets are what the demo handled last; what it moved before was out of the way), else the
    best N in the order ``times`` gives. A repeated entity keeps its first choice; a new entity takes the
    best candidate not chosen for an earlier one. ``looks``: the candidates' colour, area and position, for
    the phrase's own words to break ties (``_break_ties``).
    """
    C = len(names)
    if C == 0:
        return [Ranked(p, why="no candidate instances") for p in phrases]
    out = _rank_each(phrases, entities, names, instance_ids, seg_scores, motion, semantic)
    if times is not None:
        _order_by_interaction(out, entities, instance_ids, np.asarray(times, float), handled or [])
    if looks is not None:
        _break_ties(out, entities, looks, instance_ids)
    return out


def _last_distinct(handled: list[int], n: int) -> list[int]:
    """The last ``n`` distinct instances of ``handled``, in the order of their last handling."""
    tail: list[int] = []
    for i in reversed(handled):
        if i not in tail:
            tail.insert(0, i)
        if len(tail) == n:
            break
    return tail


def _order_by_interaction(out: list[Ranked], entities: list[int], instance_ids: list[int],
                          times: np.ndarray, handled: list[int]) -> None:
    """When every target ranked the candidates alike (then only the demo's handling tells them apart): give
    the targets the last distinct objects handled, else the chosen instances in the order they were handled."""
    firsts = {}
    for r, ent in zip(out, entities, strict=True):
        firsts.setdefault(ent, r)
    rs = list(firsts.values())
    if len(rs) < 2 or any(r.chosen is None for r in rs):
        return
    alike = all([(s["instance"], s["score"]) for s in r.scores] == [(s["instance"], s["score"]) for s in rs[0].scores]
                for r in rs)
    if not alike:
        return
    chosen = [r.chosen for r in rs]
    tail = _last_distinct([i for i in handled if i in set(map(int, instance_ids))], len(rs))
    if len(tail) == len(rs):
        ordered, how = tail, f"of the last {len(rs)} objects the gripper held"
    else:
        when = {int(i): t for i, t in zip(instance_ids, times, strict=True)}
        if any(not np.isfinite(when.get(c, np.nan)) for c in chosen):
            return
        ordered, how = sorted(chosen, key=lambda c: when[c]), "in the order of interaction"
    if ordered == chosen:
        return
    for r, c in zip(rs, ordered, strict=True):
        r.chosen, r.by_interaction = c, True
        parts = next(s for s in r.scores if s["instance"] == c)
        r.why = (f"{parts['name']}: target {rs.index(r) + 1} of {len(rs)} {how} "
                 f"(the phrases rank the candidates alike); score {parts['score']:.3f}")


def _rank_each(phrases: list[str], entities: list[int], names: list[str], instance_ids: list[int],
               seg_scores: np.ndarray, motion: np.ndarray, semantic: np.ndarray | None) -> list[Ranked]:
    C = len(names)
    out: list[Ranked] = []
    by_entity: dict[int, Ranked] = {}
    excl: set[int] = set()  # instances chosen for earlier entities
    for p, (phrase, ent) in enumerate(zip(phrases, entities, strict=True)):
        if ent in by_entity:
            out.append(by_entity[ent])
            continue
        if semantic is not None:
            sem = np.asarray(semantic[p], np.float64)
            lo, hi = sem.min(), sem.max()
            sem = (sem - lo) / (hi - lo) if hi - lo > 1e-9 else np.ones(C)
        else:
            sem = np.array([lexical_similarity(phrase, n) for n in names])
        total = (WEIGHTS["semantic"] * sem + WEIGHTS["segmentation"] * np.asarray(seg_scores, float)
                 + WEIGHTS["motion"] * np.asarray(motion, float))
        order = np.argsort(-total, kind="stable")
        r = Ranked(phrase, [{"instance": int(instance_ids[c]), "name": names[c], "score": round(float(total[c]), 4),
                             "semantic": round(float(sem[c]), 4), "segmentation": round(float(seg_scores[c]), 4),
                             "motion": round(float(motion[c]), 4)} for c in order])
        for c in order:
            if int(instance_ids[c]) not in excl:
                r.chosen = int(instance_ids[c])
                excl.add(r.chosen)
                parts = r.scores[int(np.nonzero(order == c)[0][0])]
                runner = [s for s in r.scores if s["instance"] != r.chosen]
                margin = parts["score"] - runner[0]["score"] if runner else parts["score"]
                key = max(("semantic", "motion"), key=lambda k: parts[k] - (runner[0][k] if runner else 0))
                r.why = (f"{parts['name']}: score {parts['score']:.3f} (semantic {parts['semantic']:.2f}, "
                         f"motion {parts['motion']:.2f}); margin {margin:.3f} over "
                         f"{runner[0]['name'] if runner else 'none'}, decided by {key}")
                break
        by_entity[ent] = r
        out.append(r)
    return out
