"""Instruction → ordered target phrases: a rule-based parser of English manipulation instructions.

``parse_targets("put the bowl in the drawer and close it")`` → ``["bowl", "drawer"]``.

What counts as a target: every object the gripper has to interact with, in execution order. The
direct objects of manipulation verbs are targets; destinations, receptacles and spatial references
("in the basket", "next to the plate", "of the cabinet") are not, unless a later clause manipulates
them ("... and close it" makes the drawer a target).

Grammar handled:

* verbs and paraphrases (multi-word first): pick up / lift / grab / take / grasp / hold / get,
  put / place / set / drop / move / bring / transfer / insert / hang / stack, push / slide / pull /
  press, open / slide open / pull open, close / shut / slide shut / push closed, turn on / switch on,
  turn off / switch off (also with the particle after the object: "turn the stove on");
* clause boundaries: ``and``, ``and then``, ``then``, commas, semicolons, full stops, ``after that``,
  ``finally``, ``first``, ``next``; a boundary followed by a noun phrase coordinates objects
  ("put the potato and then the banana into the basket") or, once the clause has a destination,
  starts a gapped clause with the same verb ("put the bowl on the plate and the cup in the sink");
* pronouns: ``it`` / ``them`` resolve to a previous argument. Transport verbs (pick, put, move, ...)
  take the most recent *moved* object; articulation verbs (open, close, turn on, ...) take the most
  recent argument of any role, so "put the bowl in the drawer and close it" closes the drawer;
  ``them`` after "stack A on B" is A and B;
* counts: "both moka pots" / "two bowls" give the singular phrase repeated ("moka pot", "moka pot");
  "both the soup and the sauce" is plain coordination;
* adjective coordination: "the yellow and white mug" is one phrase;
* means and instruments: "lock the door by turning the lock" → ["lock"] (the object the gripper turns);
  "use the stick to push the bottle" → ["stick"] (the gripper touches the tool only); the robot's own
  body is never a target ("put the hand into the hole" → []).

Phrase convention: determiners (the, a, both, its...) are dropped; the pre-head modifiers are kept
(colours, materials, positions: "black bowl", "top drawer", "middle black bowl", "yellow and white
mug"); post-head modifiers are dropped ("the top drawer of the cabinet" → "top drawer", "the black
bowl on the left" → "black bowl"); they stay in ``Target.modifier`` for ranking. A repeated phrase
names distinct instances only when the entity ids differ (``Target.entity``): "pick up the soup
and place it" is one target; "put the bowl on the plate and then move it to the stove" is two
manipulations of the same entity (phrases ["bowl", "bowl"], entity ids [0, 0]); "both moka pots"
is two entities ([0, 1]).

``parse_targets`` returns the phrases; ``parse`` returns ``Target`` records with verb, entity,
modifier. A learned parser (Qwen3-VL, ``mindvla.teachers``) can replace this one via
``mindvla supervise parse --parser qwen:PATH``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

# ---------------------------------------------------------------------------- lexicon
# canonical verb -> class. "grasp": held, no placement yet; "transport": moved to a destination;
# "articulate": opened/closed/switched in place; "none": no object manipulated.
VERBS: dict[str, str] = {
    "pick up": "grasp", "pick": "grasp", "lift up": "grasp", "lift": "grasp", "grab": "grasp",
    "take": "grasp",
    "take out": "grasp", "pull out": "grasp", "get out": "grasp", "grasp": "grasp", "hold": "grasp",
    "get": "grasp", "fetch": "grasp",
    "put": "transport", "place": "transport", "set": "transport", "drop": "transport",
    "move": "transport", "bring": "transport", "transfer": "transport", "insert": "transport",
    "hang": "transport", "stack": "transport", "carry": "transport", "put down": "transport",
    "set down": "transport", "place down": "transport", "relocate": "transport", "lay": "transport",
    "push": "transport", "slide": "transport", "pull": "transport", "shove": "transport",
    "drag": "transport", "nudge": "transport", "sweep": "transport", "knock over": "transport",
    "press": "articulate", "push down": "articulate", "hit": "articulate", "flip": "articulate",
    "rotate": "articulate", "twist": "articulate", "unplug": "articulate", "plug": "articulate",
    "open": "articulate", "slide open": "articulate", "pull open": "articulate", "push open": "articulate",
    "close": "articulate", "shut": "articulate", "slide shut": "articulate", "push shut": "articulate",
    "slide closed": "articulate", "push closed": "articulate", "pull closed": "articulate",
    "turn on": "articulate", "switch on": "articulate", "turn off": "articulate", "switch off": "articulate",
    "power on": "articulate", "power off": "articulate", "activate": "articulate", "start": "articulate",
    "lock": "articulate", "unlock": "articulate", "kick": "transport", "hammer": "transport",
    "use": "grasp", "throw": "transport", "toss": "transport", "pour": "transport", "wipe": "transport",
    "reach": "none", "reach to": "none", "go to": "none", "move to": "none", "wait": "none", "look at": "none",
}
# verb + particle after the object: "turn the stove on" = "turn on"
PARTICLE_VERBS = {("turn", "on"): "turn on", ("turn", "off"): "turn off", ("switch", "on"): "switch on",
                  ("switch", "off"): "switch off", ("pick", "up"): "pick up",
                  ("take", "out"): "take out", ("pull", "out"): "pull out", ("lift", "up"): "lift up",
                  ("slide", "open"): "slide open", ("pull", "open"): "pull open", ("push", "open"): "push open",
                  ("slide", "shut"): "slide shut", ("push", "shut"): "push shut", ("put", "down"): "put down",
                  ("set", "down"): "set down", ("slide", "closed"): "slide closed", ("push", "closed"): "push closed"}
PARTICLE_ONLY = {"turn", "switch"}  # bare forms that need their particle
PREPOSITIONS = [  # multi-word first
    "on top of", "in front of", "to the left of", "to the right of", "to the front of", "to the back of",
    "inside of", "out of", "next to", "close to", "away from", "on to", "in between", "left of", "right of",
    "in", "into", "on", "onto", "to", "toward", "towards", "under", "underneath", "below", "beneath",
    "above", "over", "inside", "beside", "besides", "near", "between", "behind", "at", "from", "off",
    "of", "by", "with", "against", "across", "along", "through", "around", "within", "atop", "until",
]
DETERMINERS = {"the", "a", "an", "this", "that", "these", "those", "its", "their", "his", "her", "my",
               "your", "our", "some", "any", "another", "other", "each", "every", "all", "both", "either"}
COUNTS = {"both": 2, "two": 2, "three": 3, "four": 4, "pair": 2, "2": 2, "3": 3, "4": 4}
PRONOUNS = {"it": "sg", "them": "pl", "one": "sg", "both of them": "pl", "all of them": "pl"}
BOUNDARIES = ["and then", "and after that", "and finally", "and also", "after that", "afterwards", "and",
              "then", "finally", "next", "lastly", "first", "firstly", "second", "secondly", "also",
              ",", ";", "."]
FILLERS = {"please", "gently", "carefully", "slowly", "quickly", "again", "now", "robot", "just",
           "back", "away", "together", "securely", "fully", "completely", "all the way", "kindly",
           "there", "up", "down", "it's", "firmly", "sideways", "forward", "forwards", "backward",
           "backwards", "aside", "straight", "upright"}
# the robot's own body is never a target ("put the hand into the hole")
NOT_OBJECTS = {"hand", "gripper", "arm", "robot", "end effector", "fingers", "claw"}
ADJ_COORD = {"black", "white", "red", "green", "blue", "yellow", "orange", "purple", "pink", "brown",
             "grey", "gray", "silver", "gold", "golden", "wooden", "metal", "plastic", "glass", "dark",
             "light", "striped", "plaid"}
# nouns that name a region, not an object: "on top of it", "to the left of the plate"
REGION_NOUNS = {"top", "bottom", "front", "back", "left", "right", "middle", "center", "centre", "side",
                "edge", "corner", "end", "rear", "goal", "target", "position", "location", "spot", "area"}
_LEADING = ("can you", "could you", "would you", "i want you to", "i would like you to", "you should",
            "the robot should", "robot,", "please")


# ---------------------------------------------------------------------------- records
@dataclass
class Target:
    """One manipulation of one object, in execution order."""

    phrase: str  # pre-head modifiers + head noun, e.g. "black bowl"
    verb: str  # canonical verb, e.g. "pick up"
    entity: int  # same id = same physical object (re-manipulated); different ids = distinct instances
    modifier: str = ""  # dropped post-head text, e.g. "of the cabinet", "on the left"


@dataclass
class Roles:
    """An instruction's objects by role: the manipulated targets in execution order (what the seed's parse
    yields), and apart from them the destinations and references they are put on, in or next to."""

    targets: list[str]
    destinations: list[str] = field(default_factory=list)


@dataclass
class _NP:
    phrase: str
    modifier: str
    entity: int
    count: int = 1


@dataclass
class _Clause:
    verb: str
    objects: list[_NP] = field(default_factory=list)
    dests: list[_NP] = field(default_factory=list)  # destinations / references (not targets)


# ---------------------------------------------------------------------------- tokenising
def _tokens(text: str) -> list[str]:
    t = text.lower().strip().strip('"').strip()
    for lead in _LEADING:
        if t.startswith(lead + " ") or t.startswith(lead + ","):
            t = t[len(lead):].lstrip(" ,")
    t = t.replace("’", "'")
    t = re.sub(r"([,;.!?])", r" \1 ", t)
    t = t.replace("!", ".").replace("?", ".")
    return [w for w in t.split() if w]


def _match(tokens: list[str], i: int, phrases: list[str] | set[str] | dict) -> str | None:
    """Longest phrase of ``phrases`` that starts at tokens[i]."""
    best = None
    for p in phrases:
        ws = p.split()
        if tokens[i:i + len(ws)] == ws and (best is None or len(ws) > len(best.split())):
            best = p
    return best


_PARTICLES = {p for _, p in PARTICLE_VERBS}
_PREPS_SORTED = sorted(PREPOSITIONS, key=lambda p: -len(p.split()))
_BOUNDS_SORTED = sorted(BOUNDARIES, key=lambda p: -len(p.split()))


def singular(word: str) -> str:
    """A plural noun's singular form (regular English rules; leaves non-plurals alone)."""
    irregular = {"knives": "knife", "shelves": "shelf", "leaves": "leaf", "mice": "mouse", "glasses": "glass",
                 "boxes": "box", "dishes": "dish", "peaches": "peach", "potatoes": "potato",
                 "tomatoes": "tomato", "sandwiches": "sandwich", "lunches": "lunch", "brushes": "brush"}
    if word in irregular:
        return irregular[word]
    if word.endswith("ies") and len(word) > 4:
        return word[:-3] + "y"
    if word.endswith(("sses", "shes", "ches", "xes")):
        return word[:-2]
    if word.endswith("s") and not word.endswith(("ss", "us", "is")) and len(word) > 3:
        return word[:-1]
    return word


# ---------------------------------------------------------------------------- parser
class InstructionParser:
    """Parses one instruction into clauses, then into ordered targets."""

    def __init__(self, text: str):
        self.text = text
        self.toks = _tokens(text)
        self.i = 0
        self.next_entity = 0
        self.clauses: list[_Clause] = []

    # token helpers
    def _peek(self, k: int = 0) -> str | None:
        j = self.i + k
        return self.toks[j] if j < len(self.toks) else None

    def _at_boundary(self) -> str | None:
        return _match(self.toks, self.i, _BOUNDS_SORTED) if self.i < len(self.toks) else None

    def _at_prep(self) -> str | None:
        return _match(self.toks, self.i, _PREPS_SORTED) if self.i < len(self.toks) else None

    def _at_verb(self, j: int | None = None) -> str | None:
        j = self.i if j is None else j
        if j >= len(self.toks):
            return None
        v = _match(self.toks, j, VERBS)
        if v is None and self.toks[j] in PARTICLE_ONLY:
            v = self.toks[j]
        return v

    def _skip_fillers(self) -> None:
        while self.i < len(self.toks) and (self._peek() in FILLERS or _match(self.toks, self.i, FILLERS)):
            self.i += len((_match(self.toks, self.i, FILLERS) or self._peek()).split())

    def _new_entity(self) -> int:
        self.next_entity += 1
        return self.next_entity - 1

    # noun phrases
    def _np(self) -> list[_NP] | str | None:
        """A noun phrase at the cursor: a list of NPs (counts expand), a pronoun kind, or None."""
        pron = _match(self.toks, self.i, PRONOUNS)
        if pron is not None and not (pron == "one" and self._peek(1) not in (None, ",", "and", ".")):
            self.i += len(pron.split())
            return PRONOUNS[pron]
        count = 1
        words: list[str] = []
        while self.i < len(self.toks):
            w = self.toks[self.i]
            if w in COUNTS and not words:
                if self._peek(1) == "of":  # "both of the bowls"
                    count = COUNTS[w]
                    self.i += 2
                    continue
                if w == "both" and not self._plural_head_follows():
                    self.i += 1  # "both the soup and the sauce": plain coordination
                    continue
                count = COUNTS[w]
                self.i += 1
                if self._peek() == "of":  # "both of the bowls"
                    self.i += 1
                continue
            if w in DETERMINERS and not words:
                self.i += 1
                continue
            if w == "and" and words and all(x in ADJ_COORD for x in words) and self._peek(1) is not None:
                words.append(w)  # "yellow and white mug"
                self.i += 1
                continue
            if (self._at_boundary() or self._at_prep() or w in FILLERS) and words:
                break
            if self._at_boundary() or self._at_prep():
                return None
            if words and self._at_verb() and self._peek(-1) in (",", "and"):
                break
            if words and w in _PARTICLES and (self._peek(1) is None or _match(self.toks, self.i + 1, _BOUNDS_SORTED)):
                break  # "turn the stove on", "take the can out"
            words.append(w)
            self.i += 1
        if not words:
            return None
        if count == 1 and len(words) == 1 and words[0] in ("pair",):
            return None
        if count > 1:
            words[-1] = singular(words[-1])
        phrase = " ".join(words)
        modifier = self._post_modifier()
        return [_NP(phrase, modifier, self._new_entity()) for _ in range(count)]

    def _plural_head_follows(self) -> bool:
        j = self.i + 1
        while j < len(self.toks) and not (_match(self.toks, j, _BOUNDS_SORTED) or _match(self.toks, j, _PREPS_SORTED)):
            j += 1
        head = self.toks[j - 1] if j - 1 > self.i else ""
        return bool(head) and singular(head) != head and self.toks[self.i + 1] not in DETERMINERS

    def _post_modifier(self) -> str:
        """Locative post-modifiers that do not start a destination: "of the cabinet", "on the left"."""
        start = self.i
        while self.i < len(self.toks):
            p = self._at_prep()
            if p is None:
                break
            ahead = self.toks[self.i + len(p.split()):]
            ahead = [w for w in ahead if w not in DETERMINERS]
            if p == "of" or (ahead and ahead[0] in REGION_NOUNS and p in ("on", "at", "in", "from")
                             and (len(ahead) == 1 or ahead[1] in (",", "and", "in", "on", "to", "into",
                                                                  "onto", "then", "."))):
                self.i += len(p.split())
                while self.i < len(self.toks) and not (self._at_boundary() or self._at_prep()):
                    self.i += 1
                continue
            break
        return " ".join(self.toks[start:self.i])

    def _np_then_prep(self, j: int) -> bool:
        """Whether tokens from j are a noun phrase followed by a preposition (a gapped clause)."""
        k = j
        while k < len(self.toks) and not (_match(self.toks, k, _BOUNDS_SORTED) or _match(self.toks, k, _PREPS_SORTED)):
            k += 1
        return k > j and k < len(self.toks) and _match(self.toks, k, _PREPS_SORTED) is not None

    def _np_list(self, gapped: bool = False) -> tuple[list[_NP | str], bool]:
        """Coordinated noun phrases ("the soup and the sauce", "both X and Y"); whether one ended the list.

        ``gapped``: in a destination list, "and the cup in the sink" starts a new clause instead.
        """
        out: list[_NP | str] = []
        while True:
            self._skip_fillers()
            np_ = self._np()
            if np_ is None:
                break
            out.extend(np_ if isinstance(np_, list) else [np_])
            self._skip_fillers()
            b = self._at_boundary()
            if b and b not in (",", ";", ".") and b != "first":
                j = self.i + len(b.split())
                if (j < len(self.toks) and not self._at_verb(j) and self.toks[j] not in (",", ".")
                        and not (gapped and self._np_then_prep(j))):
                    self.i = j  # "X and then Y": coordinated object
                    continue
            if b == ",":
                j = self.i + 1
                nb = _match(self.toks, j, _BOUNDS_SORTED)
                if nb:
                    j += len(nb.split())
                if j < len(self.toks) and not self._at_verb(j) and not (gapped and self._np_then_prep(j)):
                    self.i = j
                    continue
            break
        return out, bool(out)

    # clauses
    def parse(self) -> list[_Clause]:
        while self.i < len(self.toks):
            b = self._at_boundary()
            if b:
                self.i += len(b.split())
                continue
            self._skip_fillers()
            if self.i >= len(self.toks):
                break
            verb = self._at_verb()
            if verb is None:
                if self.clauses and self.clauses[-1].verb:  # gapped clause: "..., and the cup in the sink"
                    verb = self.clauses[-1].verb
                else:
                    verb = ""
            else:
                self.i += len(verb.split())
            clause = self._clause(verb)
            if clause is None:
                self.i += 1  # unparsable token: skip it
                continue
            self.clauses.append(clause)
        return self.clauses

    def _clause(self, verb: str) -> _Clause | None:
        start = self.i
        self._skip_fillers()
        objs, _ = self._np_list()
        # particle after the object: "turn the stove on", "pick the bowl up"
        p = self._peek()
        if (verb.split()[0] if verb else "", p) in PARTICLE_VERBS and verb in PARTICLE_ONLY | set(
                v.split()[0] for v, _ in PARTICLE_VERBS):
            nxt = self._peek(1)
            if nxt is None or nxt in (",", ".", "and", "then", ";") or self._at_prep_at(self.i + 1):
                verb = PARTICLE_VERBS[(verb.split()[0], p)]
                self.i += 1
        if verb in PARTICLE_ONLY:
            verb = verb + " on" if verb in ("turn", "switch") else verb
        objs = [o for o in objs if not (isinstance(o, _NP) and o.phrase in NOT_OBJECTS)]
        clause = _Clause(verb, objs)  # type: ignore[arg-type]
        if verb == "use" and self._peek() == "to" and self._at_verb(self.i + 1):
            # "use the stick to push the bottle": the gripper touches the tool only
            while self.i < len(self.toks) and not (self._at_boundary() and self._at_verb(
                    self.i + len(self._at_boundary().split()))):
                self.i += 1
            return clause
        # destinations / references: any number of prepositional phrases
        while self.i < len(self.toks):
            self._skip_fillers()
            prep = self._at_prep()
            if prep is None:
                break
            self.i += len(prep.split())
            if prep == "by" and (self._peek() or "").endswith("ing"):
                # "lock the door by turning the lock": the object touched is the gerund's object
                self.i += 1
                if self._peek() in _PARTICLES:
                    self.i += 1
                means, _ = self._np_list()
                if means:
                    clause.dests.extend(o for o in clause.objects if isinstance(o, _NP))
                    clause.objects = means
                continue
            dests, _ = self._np_list(gapped=bool(clause.objects))
            if prep.split()[-1] == "of" and clause.dests and dests and clause.dests[-1].phrase in REGION_NOUNS:
                clause.dests.pop()
            clause.dests.extend(d for d in dests if isinstance(d, _NP) or d in ("sg", "pl"))  # type: ignore
            if not dests and prep in ("inside", "in"):
                continue
        if self.i == start and not objs:
            return None
        return clause

    def _at_prep_at(self, j: int) -> bool:
        return j < len(self.toks) and _match(self.toks, j, _PREPS_SORTED) is not None


def _resolve(clauses: list[_Clause]) -> tuple[list[Target], list[_NP]]:
    """Pronouns → previous arguments; clause objects → ordered targets; clause destinations, in order."""
    targets: list[Target] = []
    destinations: list[_NP] = []
    history: list[tuple[str, _NP]] = []  # (role, np), most recent last: role "obj" or "dest"
    last_grasp_only = False
    prev_entities: set[int] = set()

    def resolve(kind: str, vclass: str, prev: _Clause | None) -> list[_NP]:
        if not history:
            return []
        if kind == "pl" and prev is not None:
            group = [o for o in prev.objects if isinstance(o, _NP)]
            if prev.verb == "stack" and len(group) == 1:
                group += [d for d in prev.dests if isinstance(d, _NP)][:1]
            if len(group) > 1:
                return group
        if vclass == "articulate":
            return [history[-1][1]]
        for role, np_ in reversed(history):
            if role == "obj":
                return [np_]
        return [history[-1][1]]

    prev: _Clause | None = None
    for cl in clauses:
        vclass = VERBS.get(cl.verb, "transport" if cl.verb else "transport")
        objs: list[_NP] = []
        plural_ref = False
        for o in cl.objects:
            objs.extend(resolve(o, vclass, prev) if isinstance(o, str) else [o])
            plural_ref |= o == "pl"

        dests: list[_NP] = []
        for d in cl.dests:
            dests.extend(resolve(d, vclass, prev) if isinstance(d, str) else [d])
        new_entities: set[int] = set()
        if vclass != "none":
            for o in objs:
                if o.entity in prev_entities and (last_grasp_only or plural_ref):
                    # "pick up X and place it ...": one manipulation; keep the placing verb
                    for t in targets:
                        if t.entity == o.entity:
                            t.verb = cl.verb
                    continue
                targets.append(Target(o.phrase, cl.verb, o.entity, o.modifier))
                new_entities.add(o.entity)
        prev_entities = new_entities
        last_grasp_only = vclass == "grasp"
        history.extend(("obj", o) for o in objs)
        history.extend(("dest", d) for d in dests if d.phrase not in REGION_NOUNS)
        if vclass == "transport":  # where things are put; a grasp's "between the plate and ..." is a reference
            destinations.extend(d for d in dests if d.phrase not in REGION_NOUNS)
        prev = cl
    return targets, destinations


def parse(text: str) -> list[Target]:
    """Ordered targets of one instruction (see the module docstring for the conventions)."""
    return _resolve(InstructionParser(text).parse())[0]


def parse_roles(text: str) -> Roles:
    """Targets in execution order and, as a separate role, where transport verbs put them (each phrase once):
    ``"put the potato and then the banana into the basket"`` → targets potato, banana; destinations basket."""
    targets, dests = _resolve(InstructionParser(text).parse())
    return Roles([t.phrase for t in targets], list(dict.fromkeys(d.phrase for d in dests)))


class RuleParser:
    """The embedded parser behind the same interface as the Qwen3-VL one (``parse``, ``roles``)."""

    name = "default:rule-parser-v1"

    def parse(self, instruction: str) -> list[str]:
        return parse_targets(instruction)

    def roles(self, instruction: str) -> Roles:
        return parse_roles(instruction)


def parse_targets(text: str) -> list[str]:
    """Ordered target phrases of one instruction: ``"put both moka pots on the stove"`` → two "moka pot"."""
    return [t.phrase for t in parse(text)]


def target_ids(phrases: list[str], entities: list[int] | None = None) -> list[str]:
    """Stable per-task ids for targets: "black_bowl", a second distinct instance "black_bowl#2"."""
    entities = entities if entities is not None else list(range(len(phrases)))
    ids: list[str] = []
    seen: dict[int, str] = {}
    used: dict[str, int] = {}
    for p, e in zip(phrases, entities, strict=True):
        if e in seen:
            ids.append(seen[e])
            continue
        base = re.sub(r"[^a-z0-9]+", "_", p.lower()).strip("_") or "target"
        used[base] = used.get(base, 0) + 1
        tid = base if used[base] == 1 else f"{base}#{used[base]}"
        seen[e] = tid
        ids.append(tid)
    return ids
