"""`heuristic`: sub-tasks from the robot's own signals and the instruction's nouns, no model.

Every frame gets a phase of a grasp cycle, found from the gripper and the end effector:

- reach: moving toward the object, until the final approach begins;
- pick: final approach (the last 10 cm above the grasp height), closing, lifting 10 cm;
- move: carrying, until the end effector stops over the target before the release;
- place: stopping, opening, and the half second after (then the next cycle's reach).

The gripper comes from the action when it is a signed command (a dimension named "gripper",
or else the last one, in the robosuite/LIBERO convention: > 0 close, < 0 open), else from
gripper positions or widths in the state (closing = the fingers' opening shrinks). Height and speed come from end-effector
positions in the state (names like `eef_pos_z`, in metres); without them fixed times stand in
(1 s before and after a grasp, 0.5 s before a release). A segment is labeled with the phase
covering most of its frames (ties go to the later phase), phrased with the instruction's
nouns: "pick up the alphabet soup and place it in the basket" gives "reach for the alphabet
soup", "pick up the alphabet soup", "move the alphabet soup to the basket", "place the
alphabet soup in the basket". An episode without a grasp is labeled with its instruction.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from dvla_data.labelers.base import EpisodeSignals, Labeler, SegmentRequest

REACH, PICK, MOVE, PLACE, WHOLE_TASK = "reach", "pick", "move", "place", "task"
PHASE_ORDER = {REACH: 0, PICK: 1, MOVE: 2, PLACE: 3, WHOLE_TASK: 0}
HOVER_M = 0.10  # final approach and lift: this far above the grasp height
MIN_RUN_S = 0.15  # gripper flicker shorter than this is ignored
RELEASE_S = 0.5  # after opening, still placing for this long
STOPPED_FRACTION = 0.25  # "stopped over the target": speed below this share of the carry speed

_PREPOSITIONS = r"on top of|in front of|next to|into|inside|onto|in|on|to|at"
_PICK_VERBS = r"pick up|pick|grab|grasp|take|lift|raise"
_PLACE_VERBS = r"place|put|drop|set|move|stack|insert|bring|transfer"
_PICK_AND_PLACE = re.compile(
    rf"^(?:{_PICK_VERBS})\s+(?:up\s+)?(?P<obj>.+?)\s+and\s+(?:{_PLACE_VERBS})\s+(?:(?:it|them)\s+)?(?P<prep>{_PREPOSITIONS})\s+(?P<target>.+)$",
    re.IGNORECASE,
)
_PLACE = re.compile(rf"^(?:{_PLACE_VERBS})\s+(?P<obj>.+?)\s+(?P<prep>{_PREPOSITIONS})\s+(?P<target>.+)$", re.IGNORECASE)
_PICK = re.compile(rf"^(?:{_PICK_VERBS})\s+(?:up\s+)?(?P<obj>.+)$", re.IGNORECASE)
_DETERMINER = re.compile(r"^(the|a|an|this|that|these|those|my|your|its|their)\s", re.IGNORECASE)
_PLACE_PREPOSITION = {"into": "in", "inside": "in", "onto": "on", "to": "at"}


@dataclass(frozen=True)
class Instruction:
    """The nouns of a task instruction: what is picked (one per grasp) and where it goes."""

    text: str
    objects: tuple[str, ...]
    target: str | None = None
    preposition: str = "in"
    pick_and_place: bool = True

    def phrase(self, phase: str, cycle: int) -> str:
        if phase == WHOLE_TASK or not self.objects:
            return self.text
        obj = self.objects[min(cycle, len(self.objects) - 1)]
        if not self.pick_and_place:  # e.g. "open the top drawer": grasp, do the task, let go
            return {REACH: f"reach for {obj}", PICK: f"grasp {obj}", MOVE: self.text, PLACE: f"release {obj}"}[phase]
        if phase == REACH:
            return f"reach for {obj}"
        if phase == PICK:
            return f"pick up {obj}"
        if phase == MOVE:
            return f"move {obj} to {self.target}" if self.target else f"lift {obj}"
        return f"place {obj} {self.preposition} {self.target}" if self.target else f"put down {obj}"


def _noun_phrase(text: str) -> str:
    text = text.strip()
    return text if _DETERMINER.match(text) else f"the {text}"


def parse_instruction(task: str) -> Instruction:
    text = " ".join(task.strip().rstrip(".!").split())
    for pattern in (_PICK_AND_PLACE, _PLACE):
        match = pattern.match(text)
        if match:
            objects = re.sub(r"^both\s+", "", match["obj"], flags=re.IGNORECASE)
            parts = [p for p in re.split(r"\s*,\s*and\s+|\s*,\s*|\s+and\s+", objects) if p.strip()]
            prep = match["prep"].lower()
            return Instruction(
                text=text,
                objects=tuple(_noun_phrase(p) for p in parts),
                target=_noun_phrase(match["target"]),
                preposition=_PLACE_PREPOSITION.get(prep, prep),
            )
    match = _PICK.match(text)
    if match:
        return Instruction(text=text, objects=(_noun_phrase(match["obj"]),))
    noun = re.search(r"\b(?:the|a|an)\s+.+$", text, re.IGNORECASE)
    return Instruction(text=text, objects=(noun[0],) if noun else (), pick_and_place=False)


# -- signals ----------------------------------------------------------------------------------
def _names(signals: EpisodeSignals, feature: str) -> list[str]:
    return [str(n).lower() for n in signals.names.get(feature) or []]


def gripper_closed(signals: EpisodeSignals) -> np.ndarray | None:
    """Per frame: is the gripper closed (commanded, else measured)? None if no gripper signal."""
    action = signals.columns.get("action")
    if action is not None and action.ndim == 2:
        names = _names(signals, "action")
        dims = [i for i, n in enumerate(names) if "gripper" in n]
        column = action[:, dims[0]] if dims else action[:, -1]
        # Only a signed open/close command counts (robosuite/LIBERO: -1 open, +1 close); a
        # width or position target (e.g. ingest's `next.gripper_width`) is read from the state.
        binary = np.all(np.abs(np.abs(column) - 1.0) < 0.5)
        if binary or (column.min() < 0 < column.max()):
            return column > 0
    state = signals.columns.get("observation.state")
    names = _names(signals, "observation.state")
    dims = [i for i, n in enumerate(names) if "gripper" in n]
    if state is None or not dims:
        return None
    width = np.abs(state[:, dims]).sum(axis=1)
    opened, narrowest = width.max(), width.min()
    if opened <= 0 or (opened - narrowest) < 0.1 * opened:
        return np.zeros(len(width), dtype=bool)  # the fingers never close: no grasp
    return width < opened - 0.3 * (opened - narrowest)


def eef_position(signals: EpisodeSignals) -> np.ndarray | None:
    """[frames, 3] end-effector position from state names ending in x, y, z (metres)."""
    state = signals.columns.get("observation.state")
    names = _names(signals, "observation.state")
    if state is None:
        return None
    found = {}
    for axis in "xyz":
        for i, name in enumerate(names):
            if name == axis or re.search(rf"pos(ition)?[_.]?{axis}$", name):
                found[axis] = i
                break
    if len(found) < 3:
        return None
    return state[:, [found["x"], found["y"], found["z"]]].astype(np.float64)


def _debounce(closed: np.ndarray, min_run: int) -> np.ndarray:
    """Absorb runs shorter than `min_run` frames into their neighbours."""
    closed = closed.copy()
    start = 0
    for end in range(1, len(closed) + 1):
        if end == len(closed) or closed[end] != closed[start]:
            if end - start < min_run and (start > 0 or end < len(closed)):
                closed[start:end] = closed[start - 1] if start > 0 else closed[end]
            start = end
    return closed


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return list(zip(edges[0::2].tolist(), edges[1::2].tolist()))


def episode_phases(signals: EpisodeSignals) -> list[tuple[str, int]]:
    """(phase, grasp cycle) for every frame of the episode."""
    length, fps = signals.length, signals.fps
    closed = gripper_closed(signals)
    if closed is None or not closed.any():
        return [(WHOLE_TASK, 0)] * length
    cycles = _runs(_debounce(closed, max(1, round(MIN_RUN_S * fps))))
    position = eef_position(signals)
    z = position[:, 2] if position is not None else None
    speed = np.linalg.norm(np.diff(position, axis=0, prepend=position[:1]), axis=1) * fps if position is not None else None

    phases: list[tuple[str, int]] = [(REACH, 0)] * length
    cycle_start = 0  # where this cycle's reach begins
    for k, (grasp, release) in enumerate(cycles):
        if z is not None:
            above = np.flatnonzero(z[cycle_start:grasp] >= z[grasp] + HOVER_M)
            approach = cycle_start + int(above[-1]) + 1 if len(above) else cycle_start
            lifted = np.flatnonzero(z[grasp:release] >= z[grasp] + HOVER_M)
            lift_end = grasp + int(lifted[0]) if len(lifted) else release
        else:
            approach = max(cycle_start, grasp - fps)
            lift_end = min(release, grasp + fps)
        if release >= length:  # still holding at the end: no place phase
            arrival = length
        elif speed is not None and release > lift_end:
            carry = speed[lift_end:release]
            moving = np.flatnonzero(carry >= STOPPED_FRACTION * np.percentile(carry, 95))
            arrival = lift_end + int(moving[-1]) + 1 if len(moving) else lift_end
        else:
            arrival = max(lift_end, release - round(RELEASE_S * fps))
        next_start = cycles[k + 1][0] if k + 1 < len(cycles) else length
        place_end = length if k + 1 == len(cycles) else min(next_start, release + round(RELEASE_S * fps))
        for phase, begin, end in ((REACH, cycle_start, approach), (PICK, approach, lift_end), (MOVE, lift_end, arrival), (PLACE, arrival, place_end)):
            phases[begin:end] = [(phase, k)] * max(0, end - begin)
        cycle_start = place_end
    return phases


def segment_phase(phases: list[tuple[str, int]], start: int, end: int) -> tuple[str, int]:
    """The (phase, cycle) covering most frames of [start, end); ties go to the later one."""
    counts: dict[tuple[str, int], int] = {}
    for item in phases[start:end]:
        counts[item] = counts.get(item, 0) + 1
    return max(counts, key=lambda item: (counts[item], item[1], PHASE_ORDER[item[0]]))


class HeuristicLabeler(Labeler):
    name = "heuristic"
    needs_images = False
    needs_signals = True
    cacheable = False  # instant and deterministic

    def settings(self) -> dict[str, Any]:
        return {"hover_m": HOVER_M, "release_s": RELEASE_S}

    def label(self, request: SegmentRequest) -> dict[str, Any]:
        if request.signals is None:
            raise ValueError("the heuristic labeler needs the episode's signals")
        phase, cycle = segment_phase(episode_phases(request.signals), request.start_frame, request.end_frame)
        return {"subtask": parse_instruction(request.task).phrase(phase, cycle)}
