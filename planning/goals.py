"""Text commands to goals: intents, target phrases, matching against the object map, goal pose.

A command ("take me to the crimson door next to the barrier", "wait 5 seconds", "come back")
is parsed by rules into an intent and, for "go to", a ``TargetPhrase``: a noun phrase, colour
attributes (synonyms folded: crimson -> red), an optional relation to an anchor phrase (next
to / near / left of / right of / in front of / behind) and an optional superlative or ordinal
("the nearest", "the second", counted by distance from the robot).

The noun phrase is embedded with the same frozen text encoder as the object map and compared
with each object's label and, when the dimensions agree, its region embedding. Only objects
scoring at least ``match_threshold`` are candidates: a phrase that names nothing known is
refused with the reason and the nearest candidates, never guessed. The threshold is calibrated
on all-MiniLM-L6-v2: paraphrases of map labels ("entrance" -> door 0.65, "doorway" -> door
0.80) score above it, unrelated words ("moon" 0.41, "car" -> road 0.57, "asdf qwer" 0.29)
below it.

Known kinds: an object labelled with one of the perception's kinds (``GoalConfig.vocabulary``)
matches only if no other kind fits the phrase clearly better, so "parking barrier" never
resolves to a safety barrier although MiniLM puts the two at 0.63.

Colours: an object's colour is the colour word of its label ("red door": the perception named
it), which rules out every other colour; for a label without one it is guessed from the region
embedding, which only lowers a mismatch's score (``region_colour_penalty``): that guess is
unreliable for kinds the perception has no colour words for. An object whose label names the
wanted colour beats every object whose colour is only guessed or unknown.

"Go back to the X" / "return to the X": among the matches, those an earlier goal reached (within
``revisit_radius_m`` of where its object was, the nearest to such a place first) win; with
none, those the robot has driven past (as near its trail); with none there either, the phrase
is matched as "go to the X".

Ordinals ("the second door", "the nearest bench", "the last sign") count the confirmed objects
of the kind (and colour, and relation) that the object map holds, by distance from where the
robot is when the command is given, nearest first; instances within ``ordinal_separation_m``
of a nearer counted one are the same object seen twice and count once. "The second door"
said in front of a door is thus the next door beyond it. Counting words ("first", "second",
"next", "last") leave out the objects behind the robot (``ordinal_ahead_deg``), as one counts
doors along a corridor; superlatives ("nearest", "farthest") count all round. A map with fewer
such objects than the ordinal asks for refuses the goal ("only 1 door known ahead") instead of
picking another.

``standoff_pose`` turns the chosen object into a reachable pose in front of it (the side facing
the robot), between ``standoff_m`` and ``max_standoff_m`` from its footprint box, on traversable
ground, at least the curb margin from any untraversable cell, and in the same free component as
the robot. An object whose surroundings are not mapped yet (beyond the planner's local map, or
unseen ground) is accepted with an unchecked nominal pose (``GoalAccepted.pose_checked`` False);
the planner makes the real pose once the ground is mapped. An object whose surroundings are
mapped but hold no reachable pose is refused.
"""

from __future__ import annotations

import enum
import logging
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from pydantic import Field
from scipy import ndimage
from skimage.graph import MCP_Geometric

from perception.vocabulary import FREE_STANDING_KINDS, OBJECT_KINDS
from planning.global_planner import cell_centre, cell_of, escape_cell
from stack.config import Section

__all__ = [
    "COLOURS",
    "Candidate",
    "GoalAccepted",
    "GoalCommand",
    "GoalConfig",
    "GoalRefused",
    "GoalResolver",
    "Intent",
    "ObjectLike",
    "TargetPhrase",
    "arrived_in_front",
    "parse_command",
    "parse_target",
    "standoff_distance",
    "standoff_pose",
    "standoff_search",
    "surroundings_mapped",
    "view_odds_admit",
]

log = logging.getLogger(__name__)


#: Object kinds of the perception's default vocabulary, colour-free.
DEFAULT_KINDS: tuple[str, ...] = OBJECT_KINDS


class GoalConfig(Section):
    """Parsing defaults, matching thresholds and standoff geometry."""

    match_threshold: float = Field(0.6, ge=-1, le=1)
    #: The kinds of object the perception names. An object labelled with one of them matches a
    #: phrase only if no other kind fits the phrase better by more than ``kind_margin``: with
    #: both "parking barrier" and "safety barrier" known kinds, "parking barrier" (0.63 to the
    #: other) never resolves to a safety barrier, while "barrier" still resolves to either.
    vocabulary: tuple[str, ...] = DEFAULT_KINDS
    kind_margin: float = Field(0.1, ge=0)
    region_threshold: float = Field(0.6, ge=-1, le=1)
    ambiguity_margin: float = Field(0.05, ge=0)
    unknown_colour_penalty: float = Field(0.05, ge=0)
    #: A colour read from an object's label ("red door": the perception named it) rules out
    #: other colours; one only guessed from the region embedding (labels without a colour
    #: word) is weak evidence and lowers the match by this much instead: the embedding of a
    #: grey lamp post in the campus scores "grey lamp post" lowest of all colours (0.075, with
    #: "brown lamp post" 0.134), so ruling it out refused "go back to the grey lamp post".
    region_colour_penalty: float = Field(0.1, ge=0)
    colour_margin: float = Field(0.02, ge=0)
    #: Ordinals count objects of the kind nearest first; instances nearer each other than this
    #: count as one object (a door fused twice is not "the first and the second door").
    ordinal_separation_m: float = Field(1.5, ge=0)
    #: ... and so do instances whose footprints lie nearer each other than this: the mapper
    #: splits a wide door seen askew. corridor_crowd's orange door (0.7 m wide) had a 0.3 m
    #: "door" 1.5 m on along its wall, its footprint about 1.0 m past the door's, and "the
    #: second door" went there. The doors of a corridor stand metres apart.
    ordinal_footprint_gap_m: float = Field(1.5, ge=0)
    #: Counting ordinals ("the second door", ``TargetPhrase.ahead``) count the objects within
    #: this bearing of the robot's heading: a robot that has turned to face the door it
    #: reached still counts the doors abeam, along the corridor (94 deg off), but not those
    #: behind it (corridor_crowd: a wall patch read as a door 1 m behind-right of the start,
    #: 114 deg off, was "the first door"). 180: all round.
    ordinal_ahead_deg: float = Field(100.0, gt=0, le=180)
    near_distance_m: float = Field(3.0, gt=0)
    default_wait_s: float = Field(10.0, gt=0)
    max_wait_s: float = Field(3600.0, gt=0)
    n_candidates: int = Field(3, ge=1)
    standoff_m: float = Field(0.8, gt=0)
    max_standoff_m: float = Field(2.5, gt=0)
    standoff_step_m: float = Field(0.25, gt=0)
    curb_margin_m: float = Field(0.45, ge=0)
    lethal_cost: float = Field(1.0, gt=0, le=1)
    allow_unknown: bool = False
    #: Whether a candidate pose counts as reachable through unknown cells (with the curb margin
    #: where their signed distance is known), as the global planner plans through them; the
    #: pose cell itself must still be known and traversable unless ``allow_unknown``.
    connect_through_unknown: bool = True
    #: Candidates this much beyond the curb margin win over those just at it: a pose on the
    #: margin's edge turns "blocked" at the next noisy map update and has to move again.
    pose_clearance_m: float = Field(0.15, ge=0)
    #: Given the robot's ground height, candidates on ground within this of it win over those
    #: on another level: a road beside the sidewalk is traversable and roomier, but a pose
    #: there is reached only over the curb.
    level_step_m: float = Field(0.07, gt=0)
    #: Candidates on cells the camera has seen as free space (free-space log-odds > 0) win over
    #: those known only from geometry or seen non-free, after the level rule: a flat cell the
    #: camera has not looked at yet is as often grass as walkway.
    prefer_seen_free: bool = True
    #: Below this fraction of known cells in the standoff band an object's surroundings count
    #: as not mapped yet (a goal is then accepted with an unchecked pose and made later).
    min_mapped_fraction: float = Field(0.6, ge=0, le=1)
    #: A pose made again on a newer map replaces the current one when it is this much nearer
    #: the object's footprint: far from the robot the map is sparse and noisy, so the first
    #: pose often lies at the band's far edge, and the ground nearer the object is only seen
    #: (and found traversable) on the way.
    closer_pose_m: float = Field(0.25, ge=0)
    #: A goal given to a robot that already stands in the object's standoff band, on ground
    #: that would make as good a pose as the best one (same level, seen free, clear of the
    #: margin's edge, reachable), ends where it is: it has arrived. corridor_crowd's first
    #: door is 2.0 m from the start; the nearest band's pose, 1.45 m on into the crowd, took
    #: the robot 59-71 s to reach in three of six runs, and the second door's goal lost that
    #: time. False: the pose is always chosen from the band (nearest first).
    stay_in_band: bool = True
    #: An object fused from fewer detections than this is only glimpsed: a single detection is
    #: as often a mislabelled region or a pedestrian as a real object. Glimpsed objects are
    #: matched only when no confirmed object matches, and then refused ("seen only n times")
    #: so that the caller asks again once the object map has seen more; never a guess.
    min_observations: int = Field(3, ge=1)
    #: The least width (the larger of its two horizontal extents, m) an object of a kind can
    #: have. A door a hand wide is something else misread: on campus_crowd's lawn a 0.17 m
    #: post seen 220 times as "green door", 4 m from the robot, was taken for "the door"
    #: over the real one (0.86 m wide) 17 m away. A tree's trunk and crown are mapped 0.4-1.8
    #: m wide; narrow_sidewalks' lamp posts read as "tree" are 0.1 m wide, and "go to the tree"
    #: stopped at one 4.4 m short of the tree ahead. Kinds are label words without colour.
    min_width_m: dict[str, float] = Field(default_factory=lambda: {"door": 0.45, "tree": 0.3})
    #: The least height (vertical extent, m) an object of a kind can have. The mapper's doors
    #: on building faces are 0.84-1.96 m tall (the 10-90 percentile of their points); the
    #: brick walls of campus_dense's passage beside the start, read as "red door" on many
    #: frames, are 0.43-0.78 m tall. One of them, 1.6 m from the waiting robot and seen 46
    #: times, outnumbered the real red door's detections and took the goal from it. The goal
    #: under way keeps its own object down to ``held_width_share`` of this too.
    min_height_m: dict[str, float] = Field(default_factory=lambda: {"door": 0.8})
    #: The highest the lowest part of an object of a kind (its extent's bottom: the 10th
    #: percentile of its points' heights) may stand above the ground beside it (the lowest
    #: tenth of the grid's elevations within ``base_ground_radius_m`` of it), m. A door reaches
    #: the floor: the doors the goals of the full runs took stood 0.15-0.45 m up (the lowest
    #: LiDAR beam meets a wall 0.9 m off 0.37 m up); corridor_crowd's yellow wall sign, 1.3-1.9
    #: m up, read as "blue door" on 3 of 3 views, stood 0.8 m up and was taken for "the
    #: second door". Without a grid, or with no ground mapped round it, it is not tested.
    max_base_m: dict[str, float] = Field(default_factory=lambda: {"door": 0.6})
    base_ground_radius_m: float = Field(1.0, gt=0)
    #: A goal under way keeps its own object down to this share of ``min_width_m``: the
    #: mapper's extent of a door seen up close and askew shrinks. narrow_sidewalks' white door
    #: was 0.58 m wide when the goal took it and 0.37 m with the robot 1.6 m from it; the goal
    #: then left it for a black door 17 m on.
    held_width_share: float = Field(0.5, ge=0, le=1)
    #: The least depth (the smaller of its two horizontal extents, m) an object of a kind can
    #: have: a tree is no flat patch. Of 1039 "tree" objects in the full runs' object maps of
    #: 2026-12-15/16, the 19 seen 3 times or more that were 0.3 m wide or more and less than
    #: 0.2 m deep all lay on building faces, corridor walls (corridor_crowd has no trees) or
    #: lamp posts; narrow_sidewalks' "go to the tree", given at the white door, went to one
    #: on the wall beside it (0.4 by 0.1 m, seen 4 times). The extents are along the map's
    #: axes: a patch on a wall at 45 deg to them is not caught. The goal under way keeps its
    #: own down to ``held_width_share`` of this too.
    min_depth_m: dict[str, float] = Field(default_factory=lambda: {"tree": 0.2})
    #: Among the confirmed objects that match, one fused from fewer than this fraction of the
    #: detections of the best-seen one is a flicker and is not counted: in a dense corridor
    #: crowd, passers-by mislabelled "door" on a few frames become doors seen 3-4 times while
    #: the real door is seen 40 times; they must neither be "the door" nor "the second door".
    evidence_ratio: float = Field(0.15, ge=0, le=1)
    #: ... unless its detections over the frames that had it in view (``n_views`` of
    #: ``planning.objects``) favour a real object over a flicker by these odds: a real one is
    #: detected on ``view_detect_probability`` of the frames that have it in plain view, a
    #: flicker on ``view_false_probability``. An object mostly hidden is seen rarely but
    #: whenever it shows: corridor_crowd's brown door 9.5 m down the wall, behind the crowd on
    #: most frames, was seen 16 times in 16 views while the door beside the robot was seen 90
    #: times; at odds of 20, a patch of the wall read as a door 4 times in 4 views became
    #: "the second door". With the defaults: 8 detections in 8 views, 9 in 10, 13 in 16.
    #: None: the evidence ratio alone.
    view_admit_odds: float | None = Field(1000.0, gt=1)
    view_detect_probability: float = Field(0.8, gt=0, lt=1)
    view_false_probability: float = Field(0.3, gt=0, lt=1)
    #: An object detected on fewer than this share of the frames that had it in view is a
    #: flicker however often it was seen (the goal under way keeps its own): a wall sign in
    #: corridor_crowd, read as "blue door" on 4 of 16 frames while the door beside the robot
    #: had been seen 20 times, became "the second door". None: off.
    flicker_view_share: float | None = Field(0.3, ge=0, le=1)
    #: "Go back to the lamp post": matches within this of an object an earlier goal reached
    #: win over the others; with none, those within this of the robot's trail (where it has
    #: driven); with none near it either, the phrase is matched as "go to". campus_crowd's
    #: robot, sent back to the grey lamp post it had reached, was sent to another one 18 m
    #: beyond it whose embedding looked greyer; and, by the trail alone, to a "lamp post"
    #: fused from a few frames beside the path it took on to the door.
    revisit_radius_m: float = Field(3.0, gt=0)
    #: ... and among those near the places goals reached, the match nearest to one of them
    #: wins, with those within this much of it: campus_crowd's robot, sent back to the grey
    #: lamp post it had reached, went to a "lamp post" read 1.1 m from the door it had reached
    #: next (both within ``revisit_radius_m`` of a place it had been to, that one nearer).
    revisit_tie_m: float = Field(0.5, ge=0)
    #: Among equally good matches the nearest wins, with the distance to one straight behind
    #: the robot counted this many times (to one abeam, halfway: the factor grows linearly in
    #: 1 - cos(bearing)): "the tree" is the one ahead, in the robot's view, rather than one as
    #: near behind it. With the robot's heading unknown, or for ordinals ("the nearest
    #: bench", "the second door"), the plain distance counts. 1: off.
    behind_distance_factor: float = Field(2.0, ge=1)
    #: Equally good matches are ranked by the way to them on the grid, counted as the global
    #: planner counts it: to within ``max_standoff_m`` of their footprint, over ground it may
    #: use, a metre costing ``1 + walk_cost_weight * cost`` (``walk_unknown_cost`` for unseen
    #: ground, as for what lies off the grid, counted in a straight line). At
    #: narrow_sidewalks' white door "the tree" meant the tree 9 m on along the walk, but the
    #: one behind the building was as near in a straight line, and the robot went to it in
    #: four full runs. False: the straight line, as before.
    rank_by_walking: bool = True
    #: the global planner's ``cost_weight`` and ``unknown_cost`` (the planner checks that they
    #: agree)
    walk_cost_weight: float = Field(4.0, ge=0)
    walk_unknown_cost: float = Field(0.6, ge=0, le=1)
    #: A goal under way switches to an equally good match this much nearer (from where the
    #: command was given) than its current object: one the object map had not confirmed when
    #: the goal was made. campus_crowd's "take me to the door" went to a window read as a door
    #: 17 m off, made first, past the real door 9 m off, confirmed (82 detections) on the way.
    #: Nearer by less, or fused from fewer detections than the current object (a walker
    #: read as a lamp post a few times, beside the path), the current object stays.
    nearer_match_m: float = Field(2.0, ge=0)
    #: A free-standing object (``shared_place_kinds``) that shares its place (centres this
    #: near across the ground) with others of another such kind, seen
    #: there more often (and at least twice ``min_observations``), is that object read
    #: another way, and is not matched: the goal
    #: under way keeps its own. narrow_sidewalks' lamp post was mapped twice, as "lamp post"
    #: (40 detections) and, at the same point, as "tree" (37), and "go to the tree" went to it
    #: in three of nine full runs, past the tree 5 m beyond it. Doors and windows are not
    #: tested: a window sits above a door. None: off.
    shared_place_m: float | None = Field(0.3, gt=0)
    shared_place_kinds: tuple[str, ...] = FREE_STANDING_KINDS


class ObjectLike(Protocol):
    """The fields of ``planning.objects.ObjectInstance`` the resolver reads."""

    id: int
    label: str
    score: float
    position_m: np.ndarray
    extent_m: np.ndarray
    embedding: np.ndarray


class Intent(enum.StrEnum):
    """What the user asked for."""

    GO_TO = "go_to"
    STOP = "stop"
    CANCEL = "cancel"
    RETURN = "return"
    WAIT = "wait"


@dataclass
class TargetPhrase:
    """A parsed target: noun phrase, colours, relation, and a superlative or ordinal."""

    noun: str
    colours: tuple[str, ...] = ()
    relation: str | None = None  # near, left_of, right_of, in_front_of, behind
    anchor: TargetPhrase | None = None
    ordinal: int | None = None  # 1-based, counted from the nearest; -1 = farthest
    #: The ordinal leaves out objects behind the robot ("the second door", "the next bench",
    #: "the last sign": ``GoalConfig.ordinal_ahead_deg``); False for superlatives ("the
    #: nearest", "the farthest"). In corridor_crowd "the second door", counted all round, was
    #: the first door 2.4 m ahead: a door read on the wall behind the start was the first.
    ahead: bool = False
    text: str = ""
    #: "go back to the bench", "return to the bench": a place the robot has been. Among the
    #: matches, those an earlier goal reached, else those near the robot's own trail, win
    #: (see ``GoalConfig.revisit_radius_m``).
    revisit: bool = False

    def describe(self) -> str:
        """Canonical text of the phrase, for messages."""
        words = []
        if self.ordinal == 1:
            words.append("first" if self.ahead else "nearest")
        elif self.ordinal == -1:
            words.append("last" if self.ahead else "farthest")
        elif self.ordinal:
            words.append(_ORDINAL_NAMES.get(self.ordinal, f"#{self.ordinal}"))
        words += [*list(self.colours), self.noun]
        s = " ".join(words)
        if self.relation and self.anchor is not None:
            s += f" {self.relation.replace('_', ' ')} {self.anchor.describe()}"
        return s


@dataclass
class GoalCommand:
    """A parsed command: the intent, and the target (go to) or duration (wait)."""

    intent: Intent
    text: str
    target: TargetPhrase | None = None
    wait_s: float | None = None


@dataclass
class Candidate:
    """An object considered for a phrase, with its match score."""

    id: int
    label: str
    position_m: np.ndarray
    score: float
    colour: str | None = None


#: equally good matches as ranked: (object id, distance key m), nearest first
Ranking = tuple[tuple[int, float], ...]


@dataclass
class GoalAccepted:
    """The goal: the matched object (None for "come back to start"), pose (x, y, yaw), score."""

    object: Any
    pose: np.ndarray
    score: float
    pose_checked: bool = True
    description: str = ""
    #: ids of every object the phrase matched on that map (for ``reresolve``'s ``known_ids``)
    match_ids: frozenset[int] = frozenset()
    #: the better matches tried first and passed over, each with why ("tree #14: none of its
    #: ... standoff cells connects to the robot"), best first
    passed_over: tuple[str, ...] = ()
    #: the equally good matches as the distance ranked them, nearest first (object id, the
    #: distance key in m: the way there, weighted by the bearing); empty for one, or for an
    #: ordinal
    ranking: Ranking = ()


@dataclass
class GoalRefused:
    """Why no goal was made, with the nearest candidates the map does hold."""

    reason: str
    candidates: list[Candidate] = field(default_factory=list)
    #: The phrase names a kind the perception can see, and the object map holds none (or not
    #: enough) that fit: looking round may find it, where asking again as it is would not.
    unseen_kind: bool = False
    #: What is missing is counted ahead of the robot ("the second door": too few known
    #: ahead): a look round would end facing where it faced, but ahead is where to look.
    ahead_only: bool = False
    #: Objects that fit are known, and none has a reachable pose in front of it on the grid
    #: given: another grid (``planner_node.crossing_nonfree_ground``) may have one.
    no_pose: bool = False
    #: Objects of the kind asked for that the map holds only in part: too narrow, short or
    #: flat for one, or seen too few times (a door the camera has seen only a strip of, at
    #: the edge of its image). A closer look (``planner_node``'s glance) may show them
    #: whole. (K, 3) positions in the map frame, nearest the robot first, the distance
    #: weighted by the bearing as equally good matches rank
    #: (``GoalConfig.behind_distance_factor``): at narrow_sidewalks' start the robot glanced
    #: at three phantom "door"s, nearest first (one 8 m off to its right across the road,
    #: one on the walk ahead), and never at the white door 8.6 m off ahead-left, glimpsed
    #: once, before its glances ran out.
    glimpsed_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))


# ------------------------------------------------------------------------------- parsing
#: Colour words and synonyms, folded to a base colour.
COLOURS: dict[str, str] = {
    "red": "red",
    "crimson": "red",
    "scarlet": "red",
    "maroon": "red",
    "burgundy": "red",
    "cherry": "red",
    "ruby": "red",
    "blue": "blue",
    "navy": "blue",
    "azure": "blue",
    "cobalt": "blue",
    "teal": "teal",
    "cyan": "teal",
    "turquoise": "teal",
    "green": "green",
    "emerald": "green",
    "lime": "green",
    "olive": "green",
    "yellow": "yellow",
    "golden": "yellow",
    "gold": "yellow",
    "amber": "yellow",
    "orange": "orange",
    "white": "white",
    "ivory": "white",
    "black": "black",
    "dark": "black",
    "grey": "grey",
    "gray": "grey",
    "silver": "grey",
    "brown": "brown",
    "wooden": "brown",
    "tan": "brown",
    "purple": "purple",
    "violet": "purple",
    "magenta": "purple",
    "pink": "pink",
}
BASE_COLOURS: tuple[str, ...] = tuple(dict.fromkeys(COLOURS.values()))

_ORDINALS: dict[str, int] = {
    "first": 1,
    "1st": 1,
    "second": 2,
    "2nd": 2,
    "third": 3,
    "3rd": 3,
    "fourth": 4,
    "4th": 4,
    "fifth": 5,
    "5th": 5,
    "sixth": 6,
    "6th": 6,
    "seventh": 7,
    "7th": 7,
    "eighth": 8,
    "8th": 8,
    "ninth": 9,
    "9th": 9,
    "tenth": 10,
    "10th": 10,
}
_ORDINAL_NAMES = {v: k for k, v in _ORDINALS.items() if not k[0].isdigit()}
_SUPERLATIVES: dict[str, int] = {
    "nearest": 1,
    "closest": 1,
    "next": 1,
    "farthest": -1,
    "furthest": -1,
}
_STOPWORDS = {"the", "a", "an", "that", "this", "some", "one", "please", "there", "thing"}
_NUMBERS = {
    "one": 1,
    "two": 2,
    "three": 3,
    "four": 4,
    "five": 5,
    "six": 6,
    "seven": 7,
    "eight": 8,
    "nine": 9,
    "ten": 10,
    "fifteen": 15,
    "twenty": 20,
    "thirty": 30,
    "sixty": 60,
}

# relations, longest first so that "to the left of" wins over "left of"
_RELATIONS: list[tuple[str, str]] = [
    ("to the left of", "left_of"),
    ("on the left of", "left_of"),
    ("left of", "left_of"),
    ("to the right of", "right_of"),
    ("on the right of", "right_of"),
    ("right of", "right_of"),
    ("in front of", "in_front_of"),
    ("behind", "behind"),
    ("next to", "near"),
    ("close to", "near"),
    ("closest to", "near"),
    ("nearest to", "near"),
    ("beside", "near"),
    ("besides", "near"),
    ("near", "near"),
    ("by", "near"),
]
_REL_RE = re.compile(r"\s(" + "|".join(re.escape(k) for k, _ in _RELATIONS) + r")\s")
_REL_MAP = dict(_RELATIONS)

_POLITE = r"(?:(?:please|ok|okay|hey|robot|now)[\s,]+)*(?:(?:can|could|would|will) you\s+)?"
_POLITE += r"(?:please\s+)?(?:i (?:want|would like|need) (?:you )?to\s+)?"
_GO_VERB = (
    r"(?:go|head|drive|move|navigate|walk|roll|get|proceed|travel|continue|return|take me|"
    r"bring me|lead me|guide me|take us|bring us|show me the way|get me)"
)
_GO_RE = re.compile(
    rf"^{_POLITE}{_GO_VERB}(?:\s+(?:over|on|back|right|straight|up|down|across))*"
    r"\s+(?:to|towards|toward|into|up to|over to|in front of|next to)\s+(?P<t>.+)$"
)
_REVISIT_RE = re.compile(r"\b(?:back|return)\b")
_FIND_RE = re.compile(rf"^{_POLITE}(?:find|approach|visit|reach|locate)\s+(?P<t>.+)$")
_WHERE_RE = re.compile(r"^(?:where is|where's)\s+(?P<t>.+)$")
_STOP_RE = re.compile(rf"^{_POLITE}(?:stop|halt|freeze|brake|stay|stand still)(?:\s.*)?$")
_CANCEL_RE = re.compile(
    rf"^{_POLITE}(?:cancel|abort|never ?mind|forget (?:it|that|about it)|scratch that)"
    r"(?:\s.*)?$"
)
_WAIT_RE = re.compile(
    rf"^{_POLITE}(?:wait|pause|hold on|hold|sit tight)"
    r"(?:\s+(?:for|about|around))*(?:\s+(?P<n>\d+(?:\.\d+)?|[a-z]+))?"
    r"(?:\s+(?P<u>s|sec|secs|second|seconds|min|mins|minute|minutes|ms))?(?:\s.*)?$"
)
_RETURN_RE = re.compile(
    rf"^{_POLITE}(?:(?:come|go|head|drive|return|get|bring yourself)\s+)?(?:back|home|return)"
    r"(?:\s+(?:to|towards))?(?:\s+(?:the|your|my|where you|where we))?"
    r"(?:\s+(?:start|starting point|starting position|beginning|origin|home|base|"
    r"started|came from|started from|began))?(?:\s+(?:point|position|place))?$"
)
_RETURN_TARGETS = {
    "start",
    "the start",
    "starting point",
    "the starting point",
    "home",
    "base",
    "the beginning",
    "where you started",
    "where we started",
    "your start",
    "the origin",
    "start position",
    "the start position",
    "where you came from",
}


def _normalise_text(text: str) -> str:
    t = text.lower().strip()
    t = re.sub(r"[^\w\s'.-]", " ", t)
    t = re.sub(r"(?<!\d)\.|\.(?!\d)", " ", t)
    return re.sub(r"\s+", " ", t).strip()


def parse_target(text: str) -> TargetPhrase | None:
    """Parse a target phrase ("the second crimson door next to the barrier").

    Returns None when no noun is left after removing articles, colours and qualifiers.
    """
    t = " " + _normalise_text(text) + " "
    relation = anchor = None
    m = _REL_RE.search(t)
    if m is not None:
        relation = _REL_MAP[m.group(1)]
        anchor = parse_target(t[m.end() :])
        head = t[: m.start()]
        if anchor is None:
            relation = None
            head = t
    else:
        head = t
    colours: list[str] = []
    ordinal: int | None = None
    ahead = False
    words = []
    for w in head.split():
        if w in COLOURS:
            colours.append(COLOURS[w])
        elif w in _ORDINALS and ordinal is None:
            ordinal, ahead = _ORDINALS[w], True
        elif w in _SUPERLATIVES and ordinal is None:
            ordinal, ahead = _SUPERLATIVES[w], w == "next"
        elif w == "last" and ordinal is None:
            ordinal, ahead = -1, True
        elif w in _STOPWORDS or w in {"coloured", "colored", "color", "colour"}:
            continue
        else:
            words.append(w)
    noun = " ".join(words).strip(" '")
    if not noun:
        if colours and anchor is None:
            return None
        if not colours:
            return None
    return TargetPhrase(
        noun=noun,
        colours=tuple(dict.fromkeys(colours)),
        relation=relation,
        anchor=anchor,
        ordinal=ordinal,
        ahead=ahead,
        text=text.strip(),
    )


def _parse_wait(m: re.Match[str], cfg: GoalConfig) -> float:
    n, unit = m.group("n"), m.group("u")
    if n is None:
        return cfg.default_wait_s
    if re.fullmatch(r"\d+(?:\.\d+)?", n):
        value = float(n)
    elif n in _NUMBERS:
        value = float(_NUMBERS[n])
    elif n in {"a", "an"}:
        value = 1.0
    else:
        return cfg.default_wait_s  # "wait here", "wait for me", "wait a moment"
    scale = {"min": 60.0, "mins": 60.0, "minute": 60.0, "minutes": 60.0, "ms": 1e-3}
    return min(value * scale.get(unit or "s", 1.0), cfg.max_wait_s)


def parse_command(text: str, cfg: GoalConfig | None = None) -> GoalCommand | GoalRefused:
    """Parse a command into an intent; a bare noun phrase means "go to" it."""
    cfg = cfg or GoalConfig()
    t = _normalise_text(text)
    if not t:
        return GoalRefused("empty command")
    if _CANCEL_RE.match(t):
        return GoalCommand(Intent.CANCEL, text)
    m = _WAIT_RE.match(t)
    if m:
        return GoalCommand(Intent.WAIT, text, wait_s=_parse_wait(m, cfg))
    if _STOP_RE.match(t):
        return GoalCommand(Intent.STOP, text)
    if _RETURN_RE.match(t):
        return GoalCommand(Intent.RETURN, text)
    revisit = False
    for rx in (_GO_RE, _FIND_RE, _WHERE_RE):
        m = rx.match(t)
        if m:
            phrase = m.group("t")
            revisit = rx is _GO_RE and bool(_REVISIT_RE.search(t[: m.start("t")]))
            break
    else:
        phrase = t
    phrase = re.sub(r"\s+(?:please|now|thanks|thank you)$", "", phrase).strip()
    if phrase in _RETURN_TARGETS or phrase.replace("the ", "", 1) in _RETURN_TARGETS:
        return GoalCommand(Intent.RETURN, text)
    target = parse_target(phrase)
    if target is None:
        return GoalRefused(f"no target named in '{text}'")
    target.revisit = revisit
    return GoalCommand(Intent.GO_TO, text, target=target)


# ------------------------------------------------------------------------------ resolving
def _label_colour(label: str) -> tuple[str | None, str]:
    """(colour, label without colour words) of an object label like "red door"."""
    colour = None
    rest = []
    for w in _normalise_text(label).split():
        if w in COLOURS and colour is None:
            colour = COLOURS[w]
        else:
            rest.append(w)
    return colour, " ".join(rest) or label


def _observations(obj: ObjectLike) -> int:
    """How many detections an object was fused from (0 when it does not say)."""
    return int(getattr(obj, "n_observations", 0))


def _width_m(obj: ObjectLike) -> float:
    """An object's width: the larger of its horizontal extents (inf when it has none)."""
    ext = np.asarray(obj.extent_m, dtype=np.float64).reshape(-1)
    return float(np.max(ext[:2])) if ext.size >= 2 and np.all(np.isfinite(ext[:2])) else np.inf


def _depth_m(obj: ObjectLike) -> float:
    """An object's depth: the smaller of its horizontal extents (inf when it has none)."""
    ext = np.asarray(obj.extent_m, dtype=np.float64).reshape(-1)
    return float(np.min(ext[:2])) if ext.size >= 2 and np.all(np.isfinite(ext[:2])) else np.inf


def _base_above_ground_m(obj: ObjectLike, grid: Any | None, radius_m: float) -> float:
    """How far the bottom of ``obj``'s extent stands above the ground beside it: the lowest
    tenth of ``grid``'s finite elevations within ``radius_m`` of it (-inf, never too high,
    without a grid, an extent or mapped ground there)."""
    elev = getattr(grid, "elevation_m", None)
    ext = np.asarray(obj.extent_m, dtype=np.float64).reshape(-1)
    pos = np.asarray(obj.position_m, dtype=np.float64).reshape(-1)
    if elev is None or ext.size < 3 or pos.size < 3 or not np.all(np.isfinite(pos[:3])):
        return -np.inf
    res = float(grid.resolution_m)
    origin = np.asarray(grid.origin_xy_m, dtype=np.float64)
    ny, nx = elev.shape
    x0, y0 = np.maximum(cell_of(pos[:2] - radius_m, res, origin), 0)
    x1, y1 = np.minimum(cell_of(pos[:2] + radius_m, res, origin) + 1, [nx, ny])
    if x1 <= x0 or y1 <= y0:
        return -np.inf
    xs = cell_centre(np.arange(x0, x1), res, origin[0])
    ys = cell_centre(np.arange(y0, y1), res, origin[1])
    near = (xs[None, :] - pos[0]) ** 2 + (ys[:, None] - pos[1]) ** 2 <= radius_m**2
    z = np.asarray(elev[y0:y1, x0:x1], dtype=np.float64)[near]
    z = z[np.isfinite(z)]
    if not z.size or not math.isfinite(ext[2]):
        return -np.inf
    return float(pos[2] - 0.5 * ext[2] - np.percentile(z, 10))


def _height_m(obj: ObjectLike) -> float:
    """An object's height: its vertical extent (inf when it has none)."""
    ext = np.asarray(obj.extent_m, dtype=np.float64).reshape(-1)
    return float(ext[2]) if ext.size >= 3 and np.isfinite(ext[2]) else np.inf


def view_odds_admit(obj: ObjectLike, cfg: GoalConfig) -> bool:
    """Whether ``obj``'s detections over the frames that had it in view pass
    ``cfg.view_admit_odds`` on their own (True when that test is off, or its views are not
    known: nothing to judge it by)."""
    n = _observations(obj)
    views = int(getattr(obj, "n_views", 0))
    if cfg.view_admit_odds is None or views <= 0:
        return True
    views = max(views, n)
    pd, pf = cfg.view_detect_probability, cfg.view_false_probability
    log_odds = n * math.log(pd / pf) + (views - n) * math.log((1 - pd) / (1 - pf))
    return log_odds >= math.log(cfg.view_admit_odds)


def _distinct_nearest_first(
    pos: np.ndarray,
    dist: np.ndarray,
    separation_m: float,
    half_m: np.ndarray | None = None,
    gap_m: float = 0.0,
) -> list[int]:
    """Indices into ``pos`` (K, 2) nearest first (by ``dist``), one per distinct object: a
    position within ``separation_m`` of a nearer kept one, or a footprint (half extents
    ``half_m`` (K, 2), axis-aligned) within ``gap_m`` of a nearer kept one's, is the same
    object seen twice."""
    half = np.zeros_like(pos) if half_m is None else np.asarray(half_m, dtype=np.float64)
    kept: list[int] = []
    for j in np.argsort(dist, kind="stable"):
        d = np.abs(pos[j] - pos[kept])  # (len(kept), 2)
        gap = np.maximum(d - half[j] - half[kept], 0.0)
        same = (np.hypot(d[:, 0], d[:, 1]) < separation_m) | (
            np.hypot(gap[:, 0], gap[:, 1]) < gap_m
        )
        if not np.any(same):
            kept.append(int(j))
    return kept


class GoalResolver:
    """Matches target phrases against an object map with a text encoder."""

    def __init__(self, encoder: Any, cfg: GoalConfig | None = None) -> None:
        self.encoder = encoder
        self.cfg = cfg or GoalConfig()

    # ---------------------------------------------------------------------------- scores
    def _scores(
        self, noun: str, objects: Sequence[ObjectLike]
    ) -> tuple[np.ndarray, list[str | None], np.ndarray, bool]:
        """Match score of each object for a noun, each object's colour (or None), whether
        the object is of the kind the noun names best (see ``GoalConfig.vocabulary``), and
        whether the noun names one of those kinds at all ("door", "entrance"; not "moon")."""
        labels = [_label_colour(o.label) for o in objects]
        kinds = list(self.cfg.vocabulary)
        texts = [noun] + [lab for _, lab in labels] + kinds
        emb = self.encoder.encode(texts)
        q = emb[0]
        n_obj = len(objects)
        label_sim = emb[1 : 1 + n_obj] @ q
        kind_sim = emb[1 + n_obj :] @ q
        score = label_sim.astype(np.float64)
        # an object labelled with a known kind is out when another kind names the noun better
        best_kind = float(np.max(kind_sim)) if kinds else -np.inf
        known_kind = np.array([lab in kinds for _, lab in labels], dtype=bool)
        right_kind = ~known_kind | (label_sim >= best_kind - self.cfg.kind_margin)
        colours = [c for c, _ in labels]
        dim = emb.shape[1]
        for i, o in enumerate(objects):
            e = np.asarray(getattr(o, "embedding", np.zeros(0)), dtype=np.float64).reshape(-1)
            n = float(np.linalg.norm(e)) if e.size == dim else 0.0
            if n < 1e-9:
                continue
            e = e / n
            region = float(e @ q)
            if region >= self.cfg.region_threshold:
                score[i] = max(score[i], region)
            if colours[i] is None:
                colours[i] = self._region_colour(e, labels[i][1])
        return score, colours, right_kind, best_kind >= self.cfg.match_threshold

    def _region_colour(self, e: np.ndarray, label: str) -> str | None:
        """The colour whose "<colour> <label>" phrase best matches a region embedding."""
        phr = self.encoder.encode([f"{c} {label}" for c in BASE_COLOURS] + [label])
        s = phr @ e
        best = int(np.argmax(s[:-1]))
        srt = np.sort(s[:-1])
        if s[best] - s[-1] < self.cfg.colour_margin or srt[-1] - srt[-2] < self.cfg.colour_margin:
            return None
        return BASE_COLOURS[best]

    def _candidates(
        self, objects: Sequence[ObjectLike], score: np.ndarray, colours: list[str | None]
    ) -> list[Candidate]:
        order = np.argsort(-score)[: self.cfg.n_candidates]
        return [
            Candidate(
                int(objects[i].id),
                str(objects[i].label),
                np.asarray(objects[i].position_m, dtype=np.float64).copy(),
                float(score[i]),
                colours[i],
            )
            for i in order
        ]

    def match(
        self,
        phrase: TargetPhrase,
        objects: Sequence[ObjectLike],
        robot_xy: np.ndarray,
        trail_xy: np.ndarray | None = None,
        heading_rad: float | None = None,
        visited_xy: np.ndarray | None = None,
        grid: Any | None = None,
    ) -> tuple[list[int], np.ndarray, GoalRefused | None]:
        """Indices of the objects a phrase denotes, best first, with scores; or a refusal.

        ``trail_xy`` (M, 2): where the robot has driven, and ``visited_xy`` (K, 2): where the
        objects earlier goals reached were, for "go back to" phrases; ``heading_rad``: the
        robot's heading, for ``behind_distance_factor``; ``grid``: the layers the way to
        equally good matches is measured on (``rank_by_walking``).
        """
        idx, score, refused, _, _ = self._match(
            phrase, objects, robot_xy, trail_xy, heading_rad, visited_xy, grid=grid
        )
        return idx, score, refused

    def _match(
        self,
        phrase: TargetPhrase,
        objects: Sequence[ObjectLike],
        robot_xy: np.ndarray,
        trail_xy: np.ndarray | None = None,
        heading_rad: float | None = None,
        visited_xy: np.ndarray | None = None,
        held_id: int | None = None,
        grid: Any | None = None,
        held_named: bool = False,
    ) -> tuple[list[int], np.ndarray, GoalRefused | None, int, Ranking]:
        """``match`` plus how many of the indices are equally good (within the ambiguity
        margin of the best; 1 for an ordinal): those the distance alone put in order
        (weighted by the bearing from ``heading_rad``, ``behind_distance_factor``), and,
        when there are several, how they ranked (``GoalAccepted.ranking``).
        ``held_id``: the object of a goal under way (``held_width_share``); ``held_named``:
        the perception named it in the phrase's colour when the goal took it."""
        c = self.cfg

        def refuse(
            reason: str, ranked: np.ndarray, ahead: bool = False, glimpsed: Any = None
        ) -> tuple[list, np.ndarray, GoalRefused, int, Ranking]:
            # a refusal, with the nearest misses (by ``ranked``) as candidates, and the
            # objects only glimpsed (``glimpsed``: a mask), nearest first as equally good
            # matches rank (weighted by the bearing from ``heading_rad``)
            cands = self._candidates(objects, ranked, colours)
            out = GoalRefused(reason, cands, names_kind, ahead)
            if glimpsed is not None and np.any(glimpsed):
                pos = np.array([np.asarray(o.position_m, float)[:3] for o in objects])[glimpsed]
                key = self._distance_key(pos[:, :2], robot_xy, heading_rad)
                out.glimpsed_m = pos[np.argsort(key, kind="stable")]
            return [], score, out, 0, ()

        noun = phrase.noun or "object"
        if not objects:
            return [], np.zeros(0), GoalRefused("the object map is empty", [], True), 0, ()
        robot_xy = np.asarray(robot_xy, dtype=np.float64)[:2]
        score, colours, right_kind, names_kind = self._scores(noun, objects)
        eff = score.copy()
        ok = score >= c.match_threshold
        if not np.any(ok):
            return refuse(
                f"nothing known matches '{noun}' (best {float(np.max(score)):.2f} < "
                f"{c.match_threshold:.2f})",
                score,
            )
        if not np.any(ok & right_kind):
            best = int(np.argmax(np.where(ok, score, -np.inf)))
            return refuse(
                f"nothing known matches '{noun}': the closest, {objects[best].label} "
                f"({score[best]:.2f}), is another kind",
                score,
            )
        ok &= right_kind
        kinds = [_label_colour(str(o.label))[1] for o in objects]
        width = np.array([_width_m(o) for o in objects])
        least = np.array([c.min_width_m.get(k, 0.0) for k in kinds])
        height = np.array([_height_m(o) for o in objects])
        lowest = np.array([c.min_height_m.get(k, 0.0) for k in kinds])
        current = np.array([held_id is not None and int(o.id) == held_id for o in objects])
        visited_gap = self._place_gaps(objects, visited_xy)
        # an object a goal reached was last seen up close, where its mapped extent shrinks
        # (corridor_crowd's first door, reached, was then too short to be "the first door" of
        # "the second door"): it keeps the allowance of a goal under way
        held = current | (visited_gap <= c.ordinal_separation_m)
        least[held] *= c.held_width_share
        lowest[held] *= c.held_width_share
        depth = np.array([_depth_m(o) for o in objects])
        shallowest = np.array([c.min_depth_m.get(k, 0.0) for k in kinds])
        shallowest[held] *= c.held_width_share
        narrow = width < least
        short = height < lowest
        flat = depth < shallowest
        highest = np.array([c.max_base_m.get(k, np.inf) for k in kinds])
        base = np.full(len(objects), -np.inf)
        for i in np.nonzero(ok & np.isfinite(highest) & ~held)[0]:
            base[i] = _base_above_ground_m(objects[i], grid, c.base_ground_radius_m)
        floating = base > highest
        short |= flat | floating
        if not np.any(ok & ~narrow & ~short):
            best = int(np.argmax(np.where(ok, score, -np.inf)))
            what = (
                f"{width[best]:.2f} m wide, too narrow for one (< {least[best]:.2f} m)"
                if narrow[best]
                else f"{depth[best]:.2f} m deep, too flat for one (< {shallowest[best]:.2f} m)"
                if flat[best]
                else f"{base[best]:.2f} m above the ground, too high for one "
                f"(> {highest[best]:.2f} m)"
                if floating[best]
                else f"{height[best]:.2f} m tall, too short for one (< {lowest[best]:.2f} m)"
            )
            return refuse(
                f"nothing known matches '{noun}': the closest, {objects[best].label} "
                f"#{objects[best].id}, is {what}",
                np.where(ok, score, -np.inf),
                glimpsed=ok & ~floating,  # a sign on a wall is no door seen in part
            )
        partial = ok & (narrow | short) & ~floating  # glimpsed too, where another passes on
        ok &= ~narrow & ~short
        n_obs = np.array([int(getattr(o, "n_observations", c.min_observations)) for o in objects])
        if c.shared_place_m is not None:
            shadow = self._read_as_another_kind(objects, kinds, n_obs) & ~current
            if np.any(ok) and not np.any(ok & ~shadow):
                best = int(np.argmax(np.where(ok, score, -np.inf)))
                return refuse(
                    f"nothing known matches '{noun}': the closest, {objects[best].label} "
                    f"#{objects[best].id}, is where {self._shadow_of(objects, kinds, n_obs, best)} "
                    "is mapped",
                    np.where(ok, score, -np.inf),
                )
            ok &= ~shadow
        confirmed = n_obs >= c.min_observations
        if not np.any(ok & confirmed):
            best = int(np.argmax(np.where(ok, score, -np.inf)))
            return refuse(
                f"'{noun}' only glimpsed so far: {objects[best].label} #{objects[best].id} "
                f"seen {n_obs[best]} times (< {c.min_observations})",
                np.where(ok, score, -np.inf),
                glimpsed=ok | partial,
            )
        ok &= confirmed
        evident = n_obs >= c.evidence_ratio * float(np.max(np.where(ok, n_obs, 0)))
        views = np.array([int(getattr(o, "n_views", 0)) for o in objects])
        views = np.where(views > 0, np.maximum(views, n_obs), 0)  # 0: not known
        if c.flicker_view_share is not None:
            flicker = (views > 0) & (n_obs < c.flicker_view_share * views)
            evident &= ~(flicker & ~current)  # the goal under way keeps its own
        if c.view_admit_odds is not None:
            pd, pf = c.view_detect_probability, c.view_false_probability
            log_odds = n_obs * math.log(pd / pf) + (views - n_obs) * math.log((1 - pd) / (1 - pf))
            evident |= (views > 0) & (log_odds >= math.log(c.view_admit_odds))
        if not np.any(ok & evident):
            best = int(np.argmax(np.where(ok, n_obs, -1)))
            return refuse(
                f"'{noun}' seen only as a flicker so far: {objects[best].label} "
                f"#{objects[best].id} detected on {n_obs[best]} of the {views[best]} frames "
                "that had it in view",
                np.where(ok, score, -np.inf),
            )
        ok &= evident
        flipped = None  # the goal's object, named in the colour when taken, now in another
        if phrase.colours:
            want = set(phrase.colours)
            for i in np.nonzero(ok)[0]:
                if colours[i] is None:
                    eff[i] -= c.unknown_colour_penalty
                elif colours[i] in want:
                    continue
                elif _label_colour(str(objects[i].label))[0] is not None:
                    ok[i] = False  # the perception named another colour
                    if held_named and current[i]:
                        flipped = int(i)
                else:
                    eff[i] -= c.region_colour_penalty  # only the embedding hints another one
            if not np.any(ok):
                masked = np.where(score >= c.match_threshold, score, -np.inf)
                return refuse(f"no {'/'.join(phrase.colours)} {noun} known", masked)
        # "back to": the matches a goal went to, else those the robot drove past, win first
        # (before the colour's naming below: the lamp post it stood at, whose colour was not
        # named, is the place)
        if phrase.revisit:
            for places in (visited_xy, trail_xy):
                been = self._near_places(objects, ok, places)
                if np.any(been) and places is visited_xy:
                    # the one a goal reached, not another match beside a place the robot
                    # went to for something else
                    been &= visited_gap <= float(np.min(visited_gap[been])) + c.revisit_tie_m
                if np.any(been):
                    ok &= been
                    break
        if phrase.colours:
            # an object the perception named in the wanted colour beats those whose colour
            # is only guessed or unknown, however near they are. The goal under way's own
            # object counts even where the evidence passed over it: campus_dense's red door
            # (seen 3 times) went to a brick wall read as a plain "door" 42 times
            named = np.array([_label_colour(str(o.label))[0] in want for o in objects])
            if held_named:
                # ... and so does the goal's object whose label has lost the colour since (the
                # label follows the latest detections): narrow_sidewalks' white door, read as a
                # plain "door" a second after the goal took it, was left for a plain "door"
                # 19 m on whose colour was only guessed, and the robot went there
                unnamed = np.array([_label_colour(str(o.label))[0] is None for o in objects])
                named |= current & unnamed
            if np.any((ok | current) & named):
                ok &= named
                if not np.any(ok):
                    return refuse(
                        f"no other {'/'.join(phrase.colours)} {noun} known",
                        np.where(named, score, -np.inf),
                    )
            elif flipped is not None:
                # ... and, with none other so named, so does one whose label names another
                # colour now (the label follows the vote of its detections): demo_red_door's
                # red door, read "red" on its first 12 frames, went "white" and back as the
                # robot stood before it, and the goal left it for a plain "door" 17 m off
                ok[:] = False
                ok[flipped] = True
        idx = np.nonzero(ok)[0]
        pos = np.array([np.asarray(objects[i].position_m, dtype=np.float64)[:2] for i in idx])
        if phrase.relation and phrase.anchor is not None:
            a_idx, _, refused = self.match(phrase.anchor, objects, robot_xy)
            if refused is not None:
                refused.reason = f"anchor '{phrase.anchor.describe()}': {refused.reason}"
                return [], score, refused, 0, ()
            anchors = np.array(
                [np.asarray(objects[i].position_m, dtype=np.float64)[:2] for i in a_idx]
            )
            keep, rank = self._relation(phrase.relation, pos, anchors, robot_xy, idx, a_idx)
            if not np.any(keep):
                return refuse(
                    f"no {noun} {phrase.relation.replace('_', ' ')} the {phrase.anchor.describe()}",
                    np.where(ok, score, -np.inf),
                )
            idx, pos, rank = idx[keep], pos[keep], rank[keep]
        else:
            rank = None
        dist = np.linalg.norm(pos - robot_xy, axis=1)
        if phrase.ordinal is not None:
            # qualifiers count the distinct objects of the kind, nearest first
            where = ""
            if phrase.ahead and heading_rad is not None and c.ordinal_ahead_deg < 180.0:
                fwd = np.array([math.cos(heading_rad), math.sin(heading_rad)])
                cos_b = ((pos - robot_xy) @ fwd) / np.maximum(dist, 1e-9)
                front = cos_b > math.cos(math.radians(c.ordinal_ahead_deg))
                idx, pos, dist, where = idx[front], pos[front], dist[front], " ahead"
            half = np.array([_half_extent(objects[i]) for i in idx]).reshape(-1, 2)
            order = _distinct_nearest_first(
                pos, dist, c.ordinal_separation_m, half, c.ordinal_footprint_gap_m
            )
            k = phrase.ordinal
            if not order:
                return refuse(
                    f"asked for '{phrase.describe()}' but no {noun} known{where}",
                    np.where(ok, score, -np.inf),
                    bool(where),
                )
            if k == -1:
                return [int(idx[order[-1]])], score, None, 1, ()
            if k > len(order):
                return refuse(
                    f"asked for '{phrase.describe()}' but only {len(order)} {noun} known{where}",
                    np.where(ok, score, -np.inf),
                    bool(where),
                )
            return [int(idx[order[k - 1]])], score, None, 1, ()
        e = eff[idx]
        best = float(np.max(e))
        pool = e >= best - c.ambiguity_margin
        key = rank if rank is not None else self._distance_key(pos, robot_xy, heading_rad)
        if rank is None and c.rank_by_walking and grid is not None and np.count_nonzero(pool) > 1:
            reach = np.array([float(np.max(_half_extent(objects[i]))) for i in idx[pool]])
            walk = walking_distance_m(grid, robot_xy, pos[pool], reach + c.max_standoff_m, c)
            key = key.copy()
            key[pool] = self._distance_key(pos[pool], robot_xy, heading_rad, walk)
        order = np.lexsort((key, ~pool))
        n_pool = int(np.count_nonzero(pool))
        ranking = (
            tuple((int(objects[idx[k]].id), float(key[k])) for k in order[:n_pool])
            if n_pool > 1
            else ()
        )
        return [int(i) for i in idx[order]], score, None, n_pool, ranking

    def _shared_places(self, objects: Sequence[ObjectLike], kinds: list[str]) -> np.ndarray:
        """(K, K) bool: free-standing objects of different kinds (``shared_place_kinds``)
        within ``shared_place_m`` of each other across the ground. Their heights are not
        compared: the "tree" read off a lamp post may be its lamp, 4 m up, or its foot."""
        c = self.cfg
        xy = np.array([np.asarray(o.position_m, dtype=np.float64)[:2] for o in objects])
        near = np.linalg.norm(xy[:, None] - xy[None], axis=2) <= float(c.shared_place_m)
        k = np.array(kinds, dtype=object)
        free = np.array([kind in c.shared_place_kinds for kind in kinds])
        return near & (k[:, None] != k[None, :]) & free[:, None] & free[None, :]

    def _place_rivals(
        self, objects: Sequence[ObjectLike], kinds: list[str], n_obs: np.ndarray
    ) -> list[tuple[str, int]]:
        """Per object: the other kind mapped at its place (``shared_place_m``) with the most
        detections there (all its objects there together), and that count; ("", 0): none."""
        shared = self._shared_places(objects, kinds)
        out: list[tuple[str, int]] = []
        for i in range(len(objects)):
            seen: dict[str, int] = {}
            for j in np.flatnonzero(shared[i]):
                seen[kinds[j]] = seen.get(kinds[j], 0) + int(n_obs[j])
            out.append(max(seen.items(), key=lambda kv: kv[1]) if seen else ("", 0))
        return out

    def _read_as_another_kind(
        self, objects: Sequence[ObjectLike], kinds: list[str], n_obs: np.ndarray
    ) -> np.ndarray:
        """(K,) bool: objects whose place another kind holds, seen there more often, and at
        least twice ``min_observations`` (two "lamp post"s of 7 and 5 detections where a
        "tree" of 9 is). A tie hides neither: at campus_crowd's start its lamp post and the
        "tree" at its point were both seen 3 times, and with both hidden "the lamp post" went
        to a phantom."""
        least = 2 * self.cfg.min_observations
        rivals = self._place_rivals(objects, kinds, n_obs)
        return np.array(
            [n >= least and n > n_obs[i] for i, (_, n) in enumerate(rivals)], dtype=bool
        )

    def _shadow_of(
        self, objects: Sequence[ObjectLike], kinds: list[str], n_obs: np.ndarray, i: int
    ) -> str:
        """The other kind at object ``i``'s place, and how often each was seen there."""
        kind, n = self._place_rivals(objects, kinds, n_obs)[i]
        return f"a {kind} ({n} detections against {n_obs[i]})"

    def _distance_key(
        self,
        pos: np.ndarray,
        robot_xy: np.ndarray,
        heading_rad: float | None,
        walk_m: np.ndarray | None = None,
    ) -> np.ndarray:
        """How near each of ``pos`` (K, 2) is for ranking equally good matches: the distance
        (the way to walk, ``walk_m``, where it is finite), weighted up towards the back by
        ``behind_distance_factor`` given a heading."""
        rel = np.asarray(pos, dtype=np.float64).reshape(-1, 2) - np.asarray(robot_xy)[:2]
        straight = np.linalg.norm(rel, axis=1)
        dist = straight
        if walk_m is not None:  # off the grid: a straight line over unseen ground
            c = self.cfg
            unseen = straight * (1.0 + c.walk_cost_weight * c.walk_unknown_cost)
            dist = np.where(np.isfinite(walk_m), np.maximum(walk_m, straight), unseen)
        f = self.cfg.behind_distance_factor
        if heading_rad is None or f <= 1.0:
            return dist
        # the bearing is the straight line's, however long the way: divided by the way to
        # walk, a tree straight ahead with a long way round to it (or none on the grid)
        # counted as half abeam, and narrow_sidewalks' "go to the tree" took the one abeam
        fwd = np.array([math.cos(heading_rad), math.sin(heading_rad)])
        cos_b = (rel @ fwd) / np.maximum(straight, 1e-9)
        return dist * (1.0 + 0.5 * (f - 1.0) * (1.0 - cos_b))

    def _nearer(
        self,
        objects: Sequence[ObjectLike],
        i: int,
        j: int,
        origin_xy: np.ndarray,
        heading_rad: float | None,
    ) -> bool:
        """Whether object ``i`` ranks ``nearer_match_m`` nearer ``origin_xy`` than ``j``."""
        pos = np.array([np.asarray(objects[k].position_m, np.float64)[:2] for k in (i, j)])
        key = self._distance_key(pos, origin_xy, heading_rad)
        return bool(key[0] + self.cfg.nearer_match_m < key[1])

    @staticmethod
    def _place_gaps(objects: Sequence[ObjectLike], places_xy: np.ndarray | None) -> np.ndarray:
        """Distance (m) of each object to the nearest of ``places_xy`` (M, 2); inf for none."""
        if places_xy is None or not len(places_xy) or not len(objects):
            return np.full(len(objects), np.inf)
        places = np.asarray(places_xy, dtype=np.float64).reshape(-1, 2)
        pos = np.array([np.asarray(o.position_m, dtype=np.float64)[:2] for o in objects])
        return np.min(np.linalg.norm(pos[:, None, :] - places[None, :, :], axis=2), axis=1)

    def _near_places(
        self, objects: Sequence[ObjectLike], ok: np.ndarray, places_xy: np.ndarray | None
    ) -> np.ndarray:
        """Which of the ``ok`` objects lie within ``revisit_radius_m`` (plus half their width)
        of one of ``places_xy`` (M, 2); none for no places."""
        been = np.zeros(len(objects), dtype=bool)
        sel = np.flatnonzero(ok)
        chosen = [objects[i] for i in sel]
        reach = self.cfg.revisit_radius_m + 0.5 * np.array([_width_m(o) for o in chosen])
        been[sel] = self._place_gaps(chosen, places_xy) <= reach
        return been

    def _relation(
        self,
        relation: str,
        pos: np.ndarray,
        anchors: np.ndarray,
        robot_xy: np.ndarray,
        idx: np.ndarray,
        a_idx: list[int],
    ) -> tuple[np.ndarray, np.ndarray]:
        """Which head objects satisfy a relation to any anchor; rank = distance to the anchor.

        left/right/in front/behind are seen from the robot: along the robot->anchor line.
        """
        keep = np.zeros(len(pos), dtype=bool)
        rank = np.full(len(pos), np.inf)
        for j, a in enumerate(anchors):
            d = np.linalg.norm(pos - a, axis=1)
            not_self = idx != a_idx[j]
            view = a - robot_xy
            nv = float(np.linalg.norm(view))
            fwd = view / nv if nv > 1e-6 else np.array([1.0, 0.0])
            left = np.array([-fwd[1], fwd[0]])
            rel = pos - a
            along = rel @ fwd
            side = rel @ left
            near = d <= self.cfg.near_distance_m
            if relation == "near":
                ok = near
            elif relation == "left_of":
                ok = near & (side > 0) & (np.abs(side) >= np.abs(along) * 0.5)
            elif relation == "right_of":
                ok = near & (side < 0) & (np.abs(side) >= np.abs(along) * 0.5)
            elif relation == "in_front_of":
                ok = near & (along < 0)
            elif relation == "behind":
                ok = near & (along > 0)
            else:
                ok = np.zeros(len(pos), dtype=bool)
            ok &= not_self
            rank = np.where(ok, np.minimum(rank, d), rank)
            keep |= ok
        return keep, rank

    # ------------------------------------------------------------------------------ goals
    def resolve(
        self,
        phrase: TargetPhrase,
        objects: Sequence[ObjectLike],
        robot_pose: np.ndarray,
        grid: Any | None = None,
        trail_xy: np.ndarray | None = None,
        visited_xy: np.ndarray | None = None,
        count_from: np.ndarray | None = None,
    ) -> GoalAccepted | GoalRefused:
        """Resolve a target phrase to an object and a standoff pose.

        ``robot_pose`` is (x, y[, yaw]) in the map frame; ``grid`` a
        ``planning.traversability.GridLayers`` (or None: the pose is the unchecked nominal
        standoff point). Tries the matching objects best first until one has a reachable pose.
        ``trail_xy``, ``visited_xy``: where the robot has driven and been to (``match``).
        ``count_from`` (x, y[, yaw]): where distances, ordinals and "ahead" are counted from
        when that is not where the robot is (a search for "the second door" counts from where
        it was asked); the pose is still made from the robot's side of the object.
        """
        pose = np.asarray(robot_pose, dtype=np.float64).reshape(-1)
        robot_xy = pose[:2]
        origin = pose if count_from is None else np.asarray(count_from, np.float64).reshape(-1)
        heading = float(origin[2]) if origin.size > 2 and np.isfinite(origin[2]) else None
        idx, score, refused, _, ranking = self._match(
            phrase, objects, origin[:2], trail_xy, heading, visited_xy, grid=grid
        )
        if refused is not None:
            return refused
        tried: list[str] = []
        ids = frozenset(int(objects[i].id) for i in idx)
        for i in idx:
            obj = objects[i]
            pose, why = standoff_search(obj, robot_xy, grid, self.cfg, stay=self.cfg.stay_in_band)
            if pose is None and grid is not None and not surroundings_mapped(obj, grid, self.cfg):
                # the object is known but the ground in front of it is not mapped yet (beyond
                # the local map, or unseen): head for it; the pose is made once it is mapped
                pose = standoff_pose(obj, robot_xy, None, self.cfg)
                assert pose is not None
                return GoalAccepted(
                    obj, pose, float(score[i]), False, phrase.describe(), ids, tuple(tried), ranking
                )
            if pose is None:
                tried.append(f"{obj.label} #{obj.id}: {why}")
                continue
            checked = grid is not None
            return GoalAccepted(
                obj, pose, float(score[i]), checked, phrase.describe(), ids, tuple(tried), ranking
            )
        _, colours, _, _ = self._scores(phrase.noun or "object", objects)
        # every match tried, best first: the first is the one the user most likely meant
        reason = "no reachable pose in front of " + "; nor in front of ".join(tried)
        return GoalRefused(reason, self._candidates(objects, score, colours), no_pose=True)

    def reresolve(
        self,
        phrase: TargetPhrase,
        objects: Sequence[ObjectLike],
        origin_xy: np.ndarray,
        robot_xy: np.ndarray,
        current_id: int | None,
        grid: Any | None = None,
        trail_xy: np.ndarray | None = None,
        visited_xy: np.ndarray | None = None,
        heading_rad: float | None = None,
        known_ids: frozenset[int] | None = None,
        left_xy: np.ndarray | None = None,
        current_label: str | None = None,
    ) -> GoalAccepted | None:
        """A better object for a goal under way, or None to keep the current one.

        The object map a goal was resolved on was made from a few frames far away: the object
        picked then may be merged into another one, dropped, relabelled, or outscored by one
        seen better on the way. The phrase is matched again (distances and ordinals still
        counted from ``origin_xy``, where the command was given, and weighted by the heading
        ``heading_rad`` it had then, so "the second door" does not change meaning as the robot
        drives). While the current object is among the equally good best matches it stays (no
        flip-flopping between near-equal objects); else the best match with a reachable (or
        not yet mapped) standoff pose replaces it. So does one ``nearer_match_m`` nearer
        ``origin_xy`` than the current one (for phrases ranked by distance), seen at least as
        often, that is not among ``known_ids``: the matches of the maps the goal was resolved
        on (None: none is new). The caller adds each answer's ``match_ids`` to them, so that a
        match that comes and goes from the best few cannot pull the goal back and forth. Nor
        is a nearer match within ``ordinal_separation_m`` of ``left_xy`` (K, 2), the places of
        the objects the goal has left: the mapper makes a dropped object anew under another
        id (campus_large_tour's lamp post goal left a "lamp post" 2.4 m short of the real one
        for it, then went back to the same place under a new id and stopped 3 m short). A
        phrase that matches nothing on the current map keeps the goal: the map only lost sight
        of it. An object the perception named in the phrase's colour is left only for another
        one so named, never for one whose colour is only guessed; so is the current one when
        its label when the goal took it (``current_label``) named the colour, and it now names
        none, or another colour.
        """
        held_named = bool(phrase.colours) and current_label is not None
        held_named = held_named and _label_colour(current_label)[0] in set(phrase.colours)
        idx, score, refused, n_best, _ = self._match(
            phrase, objects, origin_xy, trail_xy, heading_rad, visited_xy, current_id, grid,
            held_named=held_named,
        )  # fmt: skip
        if refused is not None or not idx:
            return None
        best = idx[:n_best]
        cur = [i for i in best if int(objects[i].id) == current_id]
        if cur and (
            cur[0] == best[0]
            or phrase.relation
            or known_ids is None
            or int(objects[best[0]].id) in known_ids
            or _observations(objects[best[0]]) < _observations(objects[cur[0]])
            or not self._nearer(objects, best[0], cur[0], origin_xy, heading_rad)
            or self._place_gaps([objects[best[0]]], left_xy)[0] <= self.cfg.ordinal_separation_m
        ):
            return None
        ids = frozenset(int(objects[i].id) for i in idx)
        robot_xy = np.asarray(robot_xy, dtype=np.float64)[:2]
        for i in best:
            if i in cur:
                continue
            obj = objects[i]
            pose = standoff_pose(obj, robot_xy, grid, self.cfg)
            checked = grid is not None
            if pose is None and grid is not None and not surroundings_mapped(obj, grid, self.cfg):
                pose, checked = standoff_pose(obj, robot_xy, None, self.cfg), False
            if pose is not None:
                return GoalAccepted(obj, pose, float(score[i]), checked, phrase.describe(), ids)
        return None

    def handle(
        self,
        text: str,
        objects: Sequence[ObjectLike],
        robot_pose: np.ndarray,
        grid: Any | None = None,
        start_pose: np.ndarray | None = None,
        trail_xy: np.ndarray | None = None,
        visited_xy: np.ndarray | None = None,
    ) -> tuple[GoalCommand | None, GoalAccepted | GoalRefused | None]:
        """Parse and, for go to / come back, resolve a command.

        Returns ``(command, outcome)``: outcome is the accepted goal or the refusal for go-to
        and return; None for stop, cancel and wait (the node acts on the intent itself).
        ``trail_xy`` (M, 2): where the robot has driven, and ``visited_xy`` (K, 2): where the
        objects of the goals it reached were, for "go back to the ..." commands.
        """
        cmd = parse_command(text, self.cfg)
        if isinstance(cmd, GoalRefused):
            return None, cmd
        if cmd.intent == Intent.GO_TO and cmd.target is not None:
            return cmd, self.resolve(cmd.target, objects, robot_pose, grid, trail_xy, visited_xy)
        if cmd.intent == Intent.RETURN:
            if start_pose is None:
                return cmd, GoalRefused("no start pose recorded")
            sp = np.asarray(start_pose, dtype=np.float64).reshape(-1)
            pose = np.array([sp[0], sp[1], sp[2] if sp.size > 2 else 0.0])
            return cmd, GoalAccepted(None, pose, 1.0, False, "start")
        return cmd, None


# ------------------------------------------------------------------------------ goal pose
def _grid_fields(grid: Any) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    return (
        np.asarray(grid.cost, dtype=np.float64),
        np.asarray(grid.signed_distance_m, dtype=np.float64),
        float(grid.resolution_m),
        np.asarray(grid.origin_xy_m, dtype=np.float64),
    )


def _box_distance(q: np.ndarray, centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Distance of points (..., 2) to an axis-aligned box (0 inside it)."""
    d = np.maximum(np.abs(q - centre) - half, 0.0)
    return np.hypot(d[..., 0], d[..., 1])


def _band_cells(
    obj: ObjectLike, shape: tuple[int, int], res: float, org: np.ndarray, cfg: GoalConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """Cells of the standoff band around an object that lie in the grid.

    Returns (ix, iy, centres (K, 2), box distances (K,), the fraction of the band's area that
    lies inside the grid).
    """
    p = np.asarray(obj.position_m, dtype=np.float64)[:2]
    half = _half_extent(obj)
    ny, nx = shape
    reach = half + cfg.max_standoff_m
    lo = np.floor((p - reach - org) / res).astype(int)
    hi = np.floor((p + reach - org) / res).astype(int)
    ix, iy = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
    q = (np.stack([ix, iy], axis=-1) + 0.5) * res + org
    d = _box_distance(q, p, half)
    band = (d >= cfg.standoff_m) & (d <= cfg.max_standoff_m + 1e-9)
    inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    frac = float(np.count_nonzero(band & inside)) / max(1, int(np.count_nonzero(band)))
    keep = band & inside
    return ix[keep], iy[keep], q[keep], d[keep], frac


def walking_distance_m(
    grid: Any,
    from_xy: np.ndarray,
    targets_xy: np.ndarray,
    reach_m: np.ndarray | float,
    cfg: GoalConfig,
) -> np.ndarray:
    """(K,) the way from ``from_xy`` to within ``reach_m`` of each of ``targets_xy`` (K, 2)
    and on to it in a straight line, over the grid's cells the global planner may use
    (traversable or unseen, ``curb_margin_m`` from the untraversable), each metre counted
    ``1 + walk_cost_weight * cost`` (unseen: ``walk_unknown_cost``) as the planner counts
    it, and the last straight stretch as unseen ground; inf where the grid does not connect
    them (a target off the grid, a start with no such cell within 1 m).

    The cells searched are those within the box round ``from_xy`` and the targets, grown by
    the reach and 5 m, so the cost follows the targets' spread, not the map's size.
    """
    pts = np.asarray(targets_xy, dtype=np.float64).reshape(-1, 2)
    reach = np.broadcast_to(np.asarray(reach_m, dtype=np.float64), (len(pts),))
    out = np.full(len(pts), np.inf)
    if not len(pts):
        return out
    res = float(grid.resolution_m)
    origin = np.asarray(grid.origin_xy_m, dtype=np.float64)
    ny, nx = grid.cost.shape
    start = np.asarray(from_xy, dtype=np.float64)[:2]
    grow = float(np.max(reach)) + 5.0
    lo_xy = np.minimum(pts.min(axis=0), start) - grow
    hi_xy = np.maximum(pts.max(axis=0), start) + grow
    lo = np.clip(np.floor((lo_xy - origin) / res).astype(int), 0, [nx, ny])
    hi = np.clip(np.ceil((hi_xy - origin) / res).astype(int), 0, [nx, ny])
    if np.any(hi - lo < 2):
        return out
    win = (slice(lo[1], hi[1]), slice(lo[0], hi[0]))
    cost = np.asarray(grid.cost, dtype=np.float64)[win]
    sd = np.asarray(grid.signed_distance_m, dtype=np.float64)[win]
    free = np.where(np.isfinite(cost), cost < cfg.lethal_cost, True) & np.where(
        np.isfinite(sd), sd >= cfg.curb_margin_m, True
    )
    s = np.floor((start - origin) / res).astype(int) - lo
    s_cell = escape_cell(free, s, round(1.0 / res))
    if s_cell is None:
        return out
    per_m = 1.0 + cfg.walk_cost_weight * np.where(
        np.isfinite(cost), np.clip(cost, 0.0, 1.0), cfg.walk_unknown_cost
    )
    mcp = MCP_Geometric(np.where(free, per_m, np.inf))
    field, _ = mcp.find_costs([(int(s_cell[1]), int(s_cell[0]))])
    field = np.asarray(field) * res
    unseen_m = 1.0 + cfg.walk_cost_weight * cfg.walk_unknown_cost
    ys, xs = np.mgrid[lo[1] : hi[1], lo[0] : hi[0]]
    cx, cy = (xs + 0.5) * res + origin[0], (ys + 0.5) * res + origin[1]
    for k, (p, r) in enumerate(zip(pts, reach, strict=True)):
        gap = np.hypot(cx - p[0], cy - p[1])
        near = (gap <= r) & np.isfinite(field)
        if near.any():
            out[k] = float(np.min(field[near] + unseen_m * gap[near]))
    return out


def _half_extent(obj: ObjectLike) -> np.ndarray:
    ext = np.asarray(obj.extent_m, dtype=np.float64).reshape(-1)
    if ext.size >= 2 and np.all(np.isfinite(ext[:2])):
        return 0.5 * np.clip(ext[:2], 0.0, None)
    return np.zeros(2)


def standoff_distance(obj: ObjectLike, xy: np.ndarray) -> float:
    """Distance (m) of a point to an object's footprint box (0 inside it).

    The measure ``standoff_pose`` ranks its candidates by: the planner compares the current
    pose with a fresh one by it, to move closer when the map near the object fills in.
    """
    p = np.asarray(obj.position_m, dtype=np.float64)[:2]
    return float(_box_distance(np.asarray(xy, dtype=np.float64)[:2], p, _half_extent(obj)))


def arrived_in_front(
    obj: ObjectLike, xy: np.ndarray, pose_xy: np.ndarray, near_m: float, cfg: GoalConfig
) -> bool:
    """Whether a robot at ``xy`` has arrived in front of ``obj``: within ``near_m`` of its
    standoff pose ``pose_xy`` (the same side of the object) and inside the standoff band
    (``standoff_m`` to ``max_standoff_m`` from the object's footprint), where any pose would
    do. The last decimetres to the chosen pose can be out of reach: the MPC keeps its margins
    to whatever stands beside the pose."""
    xy = np.asarray(xy, dtype=np.float64)[:2]
    if float(np.hypot(*(xy - np.asarray(pose_xy, dtype=np.float64)[:2]))) > near_m:
        return False
    return cfg.standoff_m <= standoff_distance(obj, xy) <= cfg.max_standoff_m


def surroundings_mapped(obj: ObjectLike, grid: Any, cfg: GoalConfig) -> bool:
    """Whether the ground in front of an object is mapped well enough to judge a standoff pose.

    False when less than ``min_mapped_fraction`` of the standoff band lies inside the grid
    with a known cost: the object is beyond the local map or its surroundings were not seen.
    """
    cost, _, res, org = _grid_fields(grid)
    ix, iy, _, _, frac = _band_cells(obj, cost.shape, res, org, cfg)
    if frac <= 0.0 or ix.size == 0:
        return False
    known = float(np.mean(np.isfinite(cost[iy, ix])))
    return frac * known >= cfg.min_mapped_fraction


def standoff_pose(
    obj: ObjectLike,
    robot_xy: np.ndarray,
    grid: Any | None,
    cfg: GoalConfig,
    ground_z_m: float | None = None,
) -> np.ndarray | None:
    """A pose (x, y, yaw facing the object) in front of an object, or None if none is reachable
    (``standoff_search`` says why)."""
    return standoff_search(obj, robot_xy, grid, cfg, ground_z_m)[0]


def standoff_search(
    obj: ObjectLike,
    robot_xy: np.ndarray,
    grid: Any | None,
    cfg: GoalConfig,
    ground_z_m: float | None = None,
    stay: bool = False,
) -> tuple[np.ndarray | None, str]:
    """``standoff_pose`` and, when it finds none, why: how the band's cells failed.

    Candidates are the grid cells whose distance to the object's footprint (its extent as a box
    in the map frame) lies between ``standoff_m`` and ``max_standoff_m``; measuring to the box
    and not to its circumscribed circle lets the robot stop in front of a wide, flat object (a
    door in a corridor wall) instead of a door's width away from it. A candidate must be a
    known traversable cell with signed distance >= ``curb_margin_m`` that the global planner
    can reach from the robot's cell (through such cells, and through unknown ones where
    ``connect_through_unknown``, as the planner plans through them). Candidates at least
    ``pose_clearance_m`` beyond the margin win (a pose on the margin's edge is blocked again
    by the next noisy map update), after those on the robot's level when ``ground_z_m`` (the
    height of the ground the robot stands on) is given and those the camera has seen as free
    space (``prefer_seen_free``; the grid's ``free_space_logodds``); then closer bands
    (``standoff_step_m`` wide), then the bearing closest to the robot's side (10-degree
    bins), then the lowest cost. With ``stay``, a robot whose own cell is a candidate as good
    as the best by those first three rules stays: the pose is where it is, facing the object.
    """
    p = np.asarray(obj.position_m, dtype=np.float64)[:2]
    half = _half_extent(obj)
    to_robot = np.asarray(robot_xy, dtype=np.float64)[:2] - p
    base = math.atan2(to_robot[1], to_robot[0]) if np.linalg.norm(to_robot) > 1e-6 else 0.0
    if grid is None:
        u = np.array([math.cos(base), math.sin(base)])
        # the first point along the bearing at the standoff distance from the box
        t = np.arange(0.0, float(np.linalg.norm(half)) + cfg.standoff_m + 0.05, 0.02)
        d = _box_distance(p[None] + t[:, None] * u[None], p, half)
        r = float(t[int(np.argmax(d >= cfg.standoff_m - 1e-6))])
        q = p + r * u
        return np.array([q[0], q[1], math.atan2(p[1] - q[1], p[0] - q[0])]), ""
    cost, sd, res, org = _grid_fields(grid)
    ny, nx = cost.shape
    known = np.isfinite(cost)
    free = np.where(known, cost < cfg.lethal_cost, cfg.allow_unknown)
    free &= np.where(np.isfinite(sd), sd >= cfg.curb_margin_m, cfg.allow_unknown)
    # reachability on the global planner's graph: unknown cells connect where it plans through
    link = cfg.allow_unknown or cfg.connect_through_unknown
    graph = np.where(known, cost < cfg.lethal_cost, link)
    graph &= np.where(np.isfinite(sd), sd >= cfg.curb_margin_m, link)
    labels, _ = ndimage.label(graph, structure=np.ones((3, 3), dtype=bool))
    rc = np.floor((np.asarray(robot_xy)[:2] - org) / res).astype(int)
    robot_label = 0
    if 0 <= rc[0] < nx and 0 <= rc[1] < ny:
        robot_label = labels[rc[1], rc[0]]
        if robot_label == 0:
            # the robot may stand inside the margin: the component of the cell the global
            # planner's start escape takes it to
            esc = escape_cell(graph, rc, math.ceil(1.0 / res))
            robot_label = 0 if esc is None else int(labels[esc[1], esc[0]])
    # the grid cells of the band around the object that can hold a candidate
    ix, iy, q, d, _ = _band_cells(obj, cost.shape, res, org, cfg)
    band_free = free[iy, ix]
    if not np.any(band_free):
        return None, _no_free_cell(cost[iy, ix], sd[iy, ix], cfg)
    good = band_free & (labels[iy, ix] == robot_label) if robot_label else band_free
    if not np.any(good):
        n_free = int(np.count_nonzero(band_free))
        return None, f"none of its {n_free} free standoff cells connects to the robot"
    q, d = q[good], d[good]
    c = np.nan_to_num(cost[iy[good], ix[good]], nan=1.0)
    sd_c = np.nan_to_num(sd[iy[good], ix[good]], nan=0.0)
    clear = sd_c >= cfg.curb_margin_m + cfg.pose_clearance_m
    level = np.ones(len(c), dtype=bool)
    elev = getattr(grid, "elevation_m", None)
    if ground_z_m is not None and elev is not None and math.isfinite(ground_z_m):
        z = np.asarray(elev, dtype=np.float64)[iy[good], ix[good]]
        level = ~np.isfinite(z) | (np.abs(z - ground_z_m) <= cfg.level_step_m)
    # ground the camera has seen as free space: a cell known only to the LiDAR may be grass or
    # a bed the camera has not looked at yet (it turns lethal once seen, and the pose with it)
    seen_free = np.zeros(len(c), dtype=bool)
    fr = getattr(grid, "free_space_logodds", None)
    if cfg.prefer_seen_free and fr is not None:
        fv = np.asarray(fr, dtype=np.float64)[iy[good], ix[good]]
        seen_free = np.isfinite(fv) & (fv > 0.0)
    bearing = np.arctan2(q[:, 1] - p[1], q[:, 0] - p[0])
    dev = np.abs(np.angle(np.exp(1j * (bearing - base))))
    band = np.floor((d - cfg.standoff_m) / cfg.standoff_step_m)
    # on the robot's level first, seen free next, clear of the margin's edge next, then the
    # nearest band, then bearing (in 10-degree bins), then cost, then exact distance
    keys = (d, c, np.round(dev / math.radians(10.0)), band, ~clear, ~seen_free, ~level)
    k = int(np.lexsort(keys)[0])
    at = q[k]
    if stay:
        here = np.flatnonzero((ix[good] == rc[0]) & (iy[good] == rc[1]))
        tier = np.c_[level, seen_free, clear]
        if here.size and np.all(tier[here[0]] >= tier[k]):
            at = np.asarray(robot_xy, dtype=np.float64)[:2]
    return np.array([at[0], at[1], math.atan2(p[1] - at[1], p[0] - at[0])]), ""


def _no_free_cell(cost: np.ndarray, sd: np.ndarray, cfg: GoalConfig) -> str:
    """Why no cell of a standoff band (its ``cost`` and signed distance ``sd``) can hold a pose."""
    if cost.size == 0:
        return "its standoff band lies outside the map"
    known = np.isfinite(cost)
    lethal = known & (cost >= cfg.lethal_cost)
    with np.errstate(invalid="ignore"):
        margin = known & ~lethal & ~(sd >= cfg.curb_margin_m)  # a NaN distance counts too
    parts = [
        f"{int(np.count_nonzero(m))} {what}"
        for m, what in (
            (lethal, "untraversable"),
            (margin, f"within the {cfg.curb_margin_m:.2f} m curb margin"),
            (~known, "unknown"),
        )
        if np.any(m)
    ]
    return f"none of its {cost.size} standoff cells is free ({', '.join(parts)})"
