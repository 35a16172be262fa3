"""Scenarios: a static grid, a start, a goal, movers and regions; and the map loaders.

A `Scenario` is what the rest of hybridq consumes. It is built from a map file (the plain-text
format of SPEC 2, or a Moving AI `.map` plus a `.scen` line) and the movers/regions listed in the
env config. Every validation error is a `MapError` whose message names the file and the problem.

Coordinates are `(row, col)`, row 0 at the top; outside the grid counts as wall.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hybridq.maps.choices import ACTION_NAMES_ABSOLUTE
from hybridq.maps.movers import MOVER_BUILDERS, Cell, Mover, MoverKind  # noqa: F401 (Mover: re-exported)

_log = logging.getLogger("hybridq.maps.scenario")

MAPS_DIR = Path(__file__).parent  # the shipped maps lie beside this module
MAX_MAP_BYTES = 4 * 1024 * 1024  # a 2000x2000 grid; larger files are refused before parsing
MAX_SIDE = 2048

# Headings (SPEC 3): 0 east, 1 north, 2 west, 3 south; (d_row, d_col) per heading.
HEADING_DELTAS: tuple[tuple[int, int], ...] = ((0, 1), (-1, 0), (0, -1), (1, 0))
# The three proximity sensors' directions (SPEC 3) per heading: forward, forward-left (the
# heading plus the one to its left), forward-right; each looks 1..3 steps that way.
SENSOR_DIRECTIONS: tuple[tuple[tuple[int, int], ...], ...] = tuple(
    tuple(
        (f[0] + s[0], f[1] + s[1])
        for s in ((0, 0), HEADING_DELTAS[(h + 1) % 4], HEADING_DELTAS[(h + 3) % 4])
    )
    for h, f in enumerate(HEADING_DELTAS)
)
HEADING_NAMES = ("east", "north", "west", "south")

PLAIN_FREE = ".SG"
PLAIN_CHARS = ".#SG"
MOVINGAI_FREE = ".GS"
MOVINGAI_BLOCKED = "@OTW"


class MapError(ValueError):
    """A map, scenario line, mover or region that cannot be used; the message names the source."""


@dataclass(frozen=True)
class Region:
    """A rectangle (inclusive rows/cols) with the action the `regions` agent takes there."""

    rows: tuple[int, int]
    cols: tuple[int, int]
    action: str

    def contains(self, cell: Cell) -> bool:
        r, c = cell
        return self.rows[0] <= r <= self.rows[1] and self.cols[0] <= c <= self.cols[1]


@dataclass(frozen=True, eq=False)  # eq on an ndarray field would raise; compare by identity
class Scenario:
    """One world: `blocked[r, c]` is True for static obstacles; one start, one goal."""

    name: str
    blocked: np.ndarray  # bool [H, W]
    start: Cell
    goal: Cell
    movers: tuple[MoverKind, ...] = ()
    regions: tuple[Region, ...] = ()
    start_heading: int = 0
    source: str = ""
    description: str = ""
    extra: dict = field(default_factory=dict, compare=False)

    @property
    def height(self) -> int:
        return int(self.blocked.shape[0])

    @property
    def width(self) -> int:
        return int(self.blocked.shape[1])

    @property
    def shape(self) -> tuple[int, int]:
        return self.height, self.width

    def in_bounds(self, cell: Cell) -> bool:
        return 0 <= cell[0] < self.height and 0 <= cell[1] < self.width

    def is_free(self, cell: Cell) -> bool:
        return self.in_bounds(cell) and not bool(self.blocked[cell])

    @property
    def occupied(self) -> int:
        """Static obstacle cells plus the goal: the report's "occupied space" (SPEC 6)."""
        return int(self.blocked.sum()) + 1

    def render(self, path: list[Cell] | None = None) -> str:
        """The grid as text: `#` obstacles, `S`/`G`, `*` path cells, `m` mover patrols."""
        rows = [["#" if b else "." for b in row] for row in self.blocked]
        for mv in self.movers:
            for r, c in mv.cells:
                rows[r][c] = "m"
        for r, c in path or []:
            rows[r][c] = "*"
        rows[self.start[0]][self.start[1]] = "S"
        rows[self.goal[0]][self.goal[1]] = "G"
        return "\n".join("".join(r) for r in rows)


# ---------------------------------------------------------------------------------------------
# Reading map files


def read_map_text(path: Path, what: str = "map file") -> str:
    """The text of a map (or, `what=".scen file"`, a scenario) file; `MapError` naming the
    file and `what` for a missing, empty, oversized, binary or non-UTF-8 one."""
    path = Path(path)
    if not path.exists():
        raise MapError(f"{path}: {what} not found")
    if not path.is_file():
        raise MapError(f"{path}: not a regular file")
    try:
        size = path.stat().st_size
        if size == 0:
            raise MapError(f"{path}: {what} is empty")
        if size > MAX_MAP_BYTES:
            raise MapError(f"{path}: {what} is {size} bytes, over the {MAX_MAP_BYTES}-byte limit")
        with path.open("rb") as f:
            data = f.read(MAX_MAP_BYTES + 1)  # the file may grow after stat
    except OSError as exc:
        raise MapError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None
    if len(data) > MAX_MAP_BYTES:
        raise MapError(f"{path}: {what} is over the {MAX_MAP_BYTES}-byte limit")
    if b"\x00" in data:
        raise MapError(f"{path}: not a text {what} (binary data)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise MapError(
            f"{path}: not a UTF-8 text {what} ({exc.reason} at byte {exc.start})"
        ) from None


def resolve_map_path(name_or_path: str | os.PathLike) -> Path:
    """A shipped map name (`static35`, `movingai/room-32-32-4`) or a path to a map file."""
    p = Path(name_or_path)
    # is_file, not exists: a folder named like a shipped map (a run folder `static8`) is no map
    if p.suffix == "" and not p.is_file():
        shipped = MAPS_DIR / f"{p}.map"
        if shipped.is_file():
            return shipped
        names = ", ".join(shipped_maps())
        raise MapError(f"{name_or_path}: no such map file or shipped map (shipped: {names})")
    return p


def resolve_scen_path(name_or_path: str | os.PathLike) -> Path:
    """A `.scen` path, or one shipped beside the maps (`movingai/room-32-32-4-even-1.scen`)."""
    p = Path(name_or_path)
    if not p.exists() and not p.is_absolute() and (MAPS_DIR / p).is_file():
        return MAPS_DIR / p
    return p


def shipped_maps() -> list[str]:
    """Names `resolve_map_path` takes: `static35`, ..., `movingai/arena`, ..."""
    return sorted(
        p.relative_to(MAPS_DIR).with_suffix("").as_posix() for p in MAPS_DIR.rglob("*.map")
    )


def is_movingai(text: str) -> bool:
    return text.lstrip().startswith("type ")


def parse_plain_map(text: str, source: str = "<text>") -> tuple[np.ndarray, Cell, Cell, str]:
    """Plain map: `.` free, `#` obstacle, `S` start, `G` goal; lines starting `;` are comments.

    Returns (blocked, start, goal, description) where description is the header comment text.
    """
    comments: list[str] = []
    rows: list[tuple[int, str]] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.rstrip("\r\n").rstrip()
        if line.startswith(";"):
            if not rows:
                comments.append(line[1:].strip() if len(line) > 1 else "")
            continue
        if not line:
            if rows:
                # a blank line ends the grid; anything after it must be blank or a comment
                rows.append((lineno, ""))
            continue
        rows.append((lineno, line))
    while rows and rows[-1][1] == "":
        rows.pop()
    if not rows:
        raise MapError(f"{source}: map has no grid rows")
    for lineno, line in rows:
        if line == "":
            raise MapError(f"{source}:{lineno}: blank line inside the grid")
    width = len(rows[0][1])
    if len(rows) > MAX_SIDE or width > MAX_SIDE:
        raise MapError(f"{source}: grid {len(rows)}x{width} exceeds {MAX_SIDE} per side")
    blocked = np.zeros((len(rows), width), dtype=bool)
    starts: list[Cell] = []
    goals: list[Cell] = []
    for r, (lineno, line) in enumerate(rows):
        if len(line) != width:
            raise MapError(
                f"{source}:{lineno}: ragged row: {len(line)} characters, expected {width}"
            )
        for c, ch in enumerate(line):
            if ch not in PLAIN_CHARS:
                raise MapError(
                    f"{source}:{lineno}: unknown character {ch!r} at column {c} "
                    f"(allowed: {PLAIN_CHARS!r})"
                )
            if ch == "#":
                blocked[r, c] = True
            elif ch == "S":
                starts.append((r, c))
            elif ch == "G":
                goals.append((r, c))
    start = _exactly_one(starts, "S", "start", source)
    goal = _exactly_one(goals, "G", "goal", source)
    return blocked, start, goal, "\n".join(comments).strip()


def _exactly_one(cells: list[Cell], ch: str, what: str, source: str) -> Cell:
    if not cells:
        raise MapError(f"{source}: no {what} cell ({ch!r}) in the map")
    if len(cells) > 1:
        where = ", ".join(map(str, cells[:4]))
        raise MapError(f"{source}: {len(cells)} {what} cells ({ch!r}) at {where}; expected one")
    return cells[0]


def parse_movingai_map(text: str, source: str = "<text>") -> np.ndarray:
    """Moving AI `.map`: header `type octile`, `height H`, `width W`, `map`, then H rows."""
    lines = text.splitlines()
    header: dict[str, str] = {}
    i = 0
    while i < len(lines) and lines[i].strip().lower() != "map":
        parts = lines[i].split()
        if len(parts) == 2:
            header[parts[0].lower()] = parts[1]
        elif lines[i].strip():
            raise MapError(f"{source}:{i + 1}: bad Moving AI header line {lines[i].strip()!r}")
        i += 1
    if i == len(lines):
        raise MapError(f"{source}: Moving AI map has no 'map' line")
    for key in ("type", "height", "width"):
        if key not in header:
            raise MapError(f"{source}: Moving AI header lacks '{key}'")
    if header["type"].lower() != "octile":
        _log.warning(
            "%s: Moving AI map type %r: only 'octile' is known; read as an octile grid",
            source, header["type"],
        )  # fmt: skip
    try:
        height, width = int(header["height"]), int(header["width"])
    except ValueError:
        raise MapError(f"{source}: Moving AI height/width are not integers") from None
    if not (0 < height <= MAX_SIDE and 0 < width <= MAX_SIDE):
        raise MapError(f"{source}: Moving AI size {height}x{width} out of range 1..{MAX_SIDE}")
    grid_lines = [ln.rstrip("\r\n") for ln in lines[i + 1 :]]
    while grid_lines and not grid_lines[-1].strip():
        grid_lines.pop()
    if len(grid_lines) != height:
        raise MapError(f"{source}: Moving AI map has {len(grid_lines)} rows, header says {height}")
    blocked = np.zeros((height, width), dtype=bool)
    for r, line in enumerate(grid_lines):
        lineno = i + 2 + r
        if len(line) != width:
            raise MapError(
                f"{source}:{lineno}: ragged row: {len(line)} characters, expected {width}"
            )
        for c, ch in enumerate(line):
            if ch in MOVINGAI_BLOCKED:
                blocked[r, c] = True
            elif ch not in MOVINGAI_FREE:
                raise MapError(f"{source}:{lineno}: unknown character {ch!r} at column {c}")
    return blocked


@dataclass(frozen=True)
class ScenLine:
    """One line of a Moving AI `.scen` file (coordinates converted to (row, col))."""

    bucket: int
    map_name: str
    width: int
    height: int
    start: Cell
    goal: Cell
    optimal_length: float


def read_scen(path: str | os.PathLike) -> list[ScenLine]:
    """Parse a Moving AI `.scen` file: `version 1`, then tab-separated lines (x = col, y = row)."""
    p = Path(path)
    text = read_map_text(p, ".scen file")
    lines = text.splitlines()
    if not lines or not lines[0].lower().startswith("version"):
        raise MapError(f"{p}: not a Moving AI .scen file (first line must be 'version 1')")
    out: list[ScenLine] = []
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        parts = line.split("\t") if "\t" in line else line.split()
        if len(parts) != 9:
            raise MapError(f"{p}:{lineno}: expected 9 fields, found {len(parts)}")
        try:
            b, w, h, sx, sy, gx, gy = (int(parts[k]) for k in (0, 2, 3, 4, 5, 6, 7))
            opt = float(parts[8])
        except ValueError:
            raise MapError(f"{p}:{lineno}: non-numeric field") from None
        out.append(ScenLine(b, parts[1], w, h, (sy, sx), (gy, gx), opt))
    if not out:
        raise MapError(f"{p}: .scen file has no scenario lines")
    return out


# ---------------------------------------------------------------------------------------------
# Building scenarios


def _build_mover(spec: dict, blocked: np.ndarray, source: str, k: int) -> MoverKind:
    """A mover from its config: its `kind` (default shuttle) builds itself from the rest
    (`maps/movers.py` `MOVER_BUILDERS`); a problem raises MapError naming the mover."""
    where = f"{source}: mover {k}"
    kind = str(spec.get("kind") or "shuttle")
    if kind not in MOVER_BUILDERS:
        raise MapError(f"{where}: kind must be one of {', '.join(MOVER_BUILDERS)}, not {kind!r}")
    try:
        r, c = (int(v) for v in spec["cell"])
    except (KeyError, TypeError, ValueError):
        raise MapError(f"{where}: 'cell' must be [row, col]") from None
    h, w = blocked.shape
    if not (0 <= r < h and 0 <= c < w):
        raise MapError(f"{where}: cell {(r, c)} is outside the {h}x{w} grid")
    if blocked[r, c]:
        raise MapError(f"{where}: cell {(r, c)} is on a static obstacle")
    try:
        return MOVER_BUILDERS[kind](spec, (r, c), blocked)
    except ValueError as exc:
        raise MapError(f"{where}: {exc}") from None


def _build_region(spec: dict, shape: tuple[int, int], source: str, k: int) -> Region:
    where = f"{source}: region {k}"
    try:
        rows = tuple(int(v) for v in spec["rows"])
        cols = tuple(int(v) for v in spec["cols"])
    except (KeyError, TypeError, ValueError):
        raise MapError(f"{where}: needs 'rows: [r0, r1]' and 'cols: [c0, c1]'") from None
    if len(rows) != 2 or len(cols) != 2 or rows[0] > rows[1] or cols[0] > cols[1]:
        raise MapError(f"{where}: rows/cols must be [first, last] with first <= last")
    if rows[0] < 0 or cols[0] < 0 or rows[1] >= shape[0] or cols[1] >= shape[1]:
        raise MapError(f"{where}: rectangle {rows}x{cols} leaves the {shape[0]}x{shape[1]} grid")
    action = str(spec.get("action", ""))
    if action not in ACTION_NAMES_ABSOLUTE:
        raise MapError(f"{where}: action must be one of {ACTION_NAMES_ABSOLUTE}, not {action!r}")
    return Region(rows=rows, cols=cols, action=action)  # type: ignore[arg-type]


def make_scenario(
    blocked: np.ndarray,
    start: Cell,
    goal: Cell,
    *,
    name: str = "scenario",
    movers: list[dict] | tuple = (),
    regions: list[dict] | tuple = (),
    start_heading: int = 0,
    source: str = "<scenario>",
    description: str = "",
) -> Scenario:
    """Validate and assemble a Scenario; raises MapError naming `source` on any problem."""
    blocked = np.asarray(blocked, dtype=bool)
    h, w = blocked.shape
    for what, cell in (("start", start), ("goal", goal)):
        r, c = cell
        if not (0 <= r < h and 0 <= c < w):
            raise MapError(f"{source}: {what} {cell} is outside the {h}x{w} grid")
        if blocked[r, c]:
            raise MapError(f"{source}: {what} {cell} is on an obstacle")
    if tuple(start) == tuple(goal):
        raise MapError(f"{source}: start and goal are the same cell {tuple(start)}")
    if int(start_heading) not in range(4):
        raise MapError(f"{source}: start_heading must be 0..3, not {start_heading}")
    built = tuple(_build_mover(dict(m), blocked, source, k) for k, m in enumerate(movers))
    for k, mv in enumerate(built):
        if tuple(start) in mv.cells:
            raise MapError(f"{source}: mover {k} patrol covers the start cell {tuple(start)}")
        # legal but doubtful: one warning line each
        if tuple(goal) in mv.cells:
            _log.warning(
                "%s: mover %d patrol covers the goal %s: the goal is blocked while it is there",
                source, k, tuple(goal),
            )  # fmt: skip
        same = [j for j in range(k) if built[j] == mv]
        if same:
            _log.warning("%s: mover %d is a duplicate of mover %d", source, k, same[0])
    regs = tuple(_build_region(dict(g), (h, w), source, k) for k, g in enumerate(regions))
    return Scenario(
        name=name,
        blocked=blocked,
        start=(int(start[0]), int(start[1])),
        goal=(int(goal[0]), int(goal[1])),
        movers=built,
        regions=regs,
        start_heading=int(start_heading),
        source=source,
        description=description,
    )


def load_scenario(
    map_path: str | os.PathLike,
    *,
    movers: list[dict] | tuple = (),
    regions: list[dict] | tuple = (),
    start_heading: int = 0,
    name: str | None = None,
) -> Scenario:
    """Load a plain-text map (or a shipped map by name) into a Scenario."""
    path = resolve_map_path(map_path)
    text = read_map_text(path)
    if is_movingai(text):
        raise MapError(f"{path}: Moving AI map: use load_movingai_scenarios with a .scen file")
    blocked, start, goal, desc = parse_plain_map(text, str(path))
    return make_scenario(
        blocked,
        start,
        goal,
        name=name or path.stem,
        movers=movers,
        regions=regions,
        start_heading=start_heading,
        source=str(path),
        description=desc,
    )


def load_movingai_scenarios(
    map_path: str | os.PathLike,
    scen_path: str | os.PathLike | None = None,
    lines: list[int] | None = None,
    *,
    starts_goals: list[tuple[Cell, Cell]] | None = None,
    movers: list[dict] | tuple = (),
    start_heading: int = 0,
) -> list[Scenario]:
    """One Scenario per selected `.scen` line (0-based indices into its scenario lines).

    `starts_goals` gives explicit (start, goal) pairs instead of a `.scen` file.
    """
    path = Path(map_path)
    blocked = parse_movingai_map(read_map_text(path), str(path))
    pairs: list[tuple[Cell, Cell, str]] = []
    if scen_path is not None:
        scen = read_scen(scen_path)
        chosen = range(len(scen)) if lines is None else lines
        for i in chosen:
            if not 0 <= int(i) < len(scen):
                raise MapError(f"{scen_path}: line index {i} out of range 0..{len(scen) - 1}")
            sl = scen[int(i)]
            if (sl.height, sl.width) != blocked.shape:
                raise MapError(
                    f"{scen_path}: scenario is for a {sl.height}x{sl.width} map, "
                    f"{path} is {blocked.shape[0]}x{blocked.shape[1]}"
                )
            pairs.append((sl.start, sl.goal, f"{path.stem}#{i}"))
    for k, (s, g) in enumerate(starts_goals or []):
        pairs.append(((int(s[0]), int(s[1])), (int(g[0]), int(g[1])), f"{path.stem}@{k}"))
    if not pairs:
        raise MapError(f"{path}: no start/goal given (pass a .scen file or start and goal)")
    return [
        make_scenario(
            blocked,
            s,
            g,
            name=nm,
            movers=movers,
            start_heading=start_heading,
            source=str(path),
        )
        for s, g, nm in pairs
    ]
