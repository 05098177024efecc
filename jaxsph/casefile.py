"""Case files: a scene described in TOML (docs/scenes.md), read with ``tomllib``.

A case file only describes: the tank, the blocks of water, the obstacles, the model,
the resolution, the times and the gauges. ``load`` checks every key and value and
returns a ``Case``;
``Case.scene()`` builds the Scene through scenes.tank, with the file's full text in
its meta (``case_toml``), which the output file keeps as an attribute. A bad file
raises ``CaseError``, whose one-line message names the file, the key and the problem.

The built-in cases are shipped as files in jaxsph/scenes (``shipped``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tomllib

from jaxsph.packing import DEFAULT_DENSITIES, DENSITIES
from jaxsph.scenes.base import PRECISIONS, with_arithmetic
from jaxsph.scenes.tank import FACES, FACES_2D, Block, BoxError, lattice_block, snap

#: The lengths that ``resolution.particles`` may span.
NAMED_LENGTHS = ("length_scale", "tank.length", "tank.height", "tank.width")
#: The Params a case file may set, all >= 0 (state.Params: their units).
PARAMS = ("cs", "eps", "nu", "alpha", "delta_h", "wall_k", "k_visc", "delta")
DEFAULT_SAVE_EVERY = 0.02  # s
SHIPPED_DIR = os.path.join(os.path.dirname(__file__), "scenes")


class CaseError(ValueError):
    """A case file that cannot be run; the message is one line naming the key."""


def shipped() -> dict[str, str]:
    """The case files shipped with jaxsph: {file name: path}, sorted by name."""
    names = sorted(n for n in os.listdir(SHIPPED_DIR) if n.endswith(".toml"))
    return {n: os.path.join(SHIPPED_DIR, n) for n in names}


def resolve(path: str) -> str:
    """``path`` where it is a file; else the shipped case of that file name."""
    if os.path.isfile(path):
        return path
    cases = shipped()
    if os.path.basename(path) == path and path in cases:
        return cases[path]
    known = ", ".join(cases)
    raise CaseError(f"{path}: no such case file (the shipped ones are {known})")


# ---------------------------------------------------------------------------- checks


class _Table:
    """A TOML table being read: each ``take`` removes a key, ``done`` refuses the rest."""

    def __init__(self, source: str, key: str, value):
        self.source, self.key = source, key
        if not isinstance(value, dict):
            self.fail(f"must be a table, not {_kind(value)}")
        self.items = dict(value)

    def path(self, name: str) -> str:
        return f"{self.key}.{name}" if self.key else name

    def fail(self, problem: str, name: str | None = None):
        where = self.key if name is None else self.path(name)
        raise CaseError(f"{self.source}: {where}: {problem}")

    def take(self, name: str, check, *, default=None, required: bool = False):
        if name not in self.items:
            if required:
                self.fail("is missing", name)
            return default
        value = self.items.pop(name)
        try:
            return check(value)
        except _Bad as e:
            self.fail(str(e), name)

    def sub(self, name: str, *, required: bool = False) -> _Table:
        if name not in self.items and not required:
            return _Table(self.source, self.path(name), {})
        if name not in self.items:
            self.fail("is missing", name)
        return _Table(self.source, self.path(name), self.items.pop(name))

    def done(self, allowed) -> None:
        for name in self.items:
            self.fail(f"unknown key; expected {', '.join(allowed)}", name)


class _Bad(Exception):
    pass


def _kind(value) -> str:
    names = {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
             list: "an array", dict: "a table"}  # fmt: skip
    return names.get(type(value), type(value).__name__)


def _number(*, minimum: float | None = 0.0, strict: bool = True):
    def check(v):
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise _Bad(f"must be a number, not {_kind(v)} {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise _Bad(f"must be a finite number, not {v}")
        if minimum is not None and (v < minimum or (strict and v == minimum)):
            raise _Bad(f"must be {'>' if strict else '>='} {minimum:g}, not {v:g}")
        return v

    return check


def _integer(*, choices=None, minimum=None):
    def check(v):
        if isinstance(v, bool) or not isinstance(v, int):
            raise _Bad(f"must be a whole number, not {_kind(v)} {v!r}")
        if choices is not None and v not in choices:
            raise _Bad(f"must be one of {', '.join(map(str, choices))}, not {v}")
        if minimum is not None and v < minimum:
            raise _Bad(f"must be at least {minimum}, not {v}")
        return v

    return check


def _boolean(v):
    if not isinstance(v, bool):
        raise _Bad(f"must be true or false, not {_kind(v)} {v!r}")
    return v


def _string(v):
    if not isinstance(v, str):
        raise _Bad(f"must be a string, not {_kind(v)} {v!r}")
    return v


def _choice(options):
    def check(v):
        _string(v)
        if v not in options:
            raise _Bad(f"must be one of {', '.join(map(repr, options))}, not {v!r}")
        return v

    return check


def _vector(dim: int, *, positive: bool = False):
    def check(v):
        if not isinstance(v, list):
            raise _Bad(f"must be an array of {dim} numbers, not {_kind(v)} {v!r}")
        if len(v) != dim:
            raise _Bad(f"must have {dim} numbers (x, y{', z' if dim == 3 else ''}), not {len(v)}")
        num = _number(minimum=0.0 if positive else None)
        try:
            return tuple(num(x) for x in v)
        except _Bad as e:
            raise _Bad(f"{e} (in {v})") from None

    return check


# ------------------------------------------------------------------------------ Case


@dataclasses.dataclass(frozen=True)
class Box:
    """An axis-aligned box: lower corner ``lo`` and ``size`` (d,) in m."""

    lo: tuple[float, ...]
    size: tuple[float, ...]

    @property
    def hi(self) -> tuple[float, ...]:
        return tuple(a + s for a, s in zip(self.lo, self.size, strict=True))


@dataclasses.dataclass(frozen=True)
class Case:
    """A checked case file. Lengths in m, times in s; ``text`` is the file's full text.

    tank: (length, height, width) (width 0 in 2D); faces: each face's kind
    (scenes.tank.FACES); blocks: the water (scenes.tank.Block); model: 'sph', 'xsph'
    or 'les'; params: Params overrides; physics: Physics overrides; c0: speed of sound
    (None: the scene's default); dt: None for the scene's default; gauges:
    jaxsph.gauges' Pressure, Height and Front; obstacles: solid boxes (Block).
    """

    source: str
    text: str
    name: str
    description: str
    dim: int
    tank: tuple[float, float, float]
    faces: dict
    blocks: tuple[Block, ...]
    length_scale: float
    model: str
    stabilise: bool
    precision: str
    params: dict
    physics: dict
    c0: float | None
    dx: float
    dt: float | None
    t_end: float
    save_every: float
    gauges: tuple = ()
    obstacles: tuple = ()
    settle: bool = False
    settle_seed: int = 0
    settle_densities: str = DEFAULT_DENSITIES

    def fail(self, key: str, problem: str):
        raise CaseError(f"{self.source}: {key}: {problem}")

    def scene(self, *, settle_log=None, settle_from: str | None = None):
        """The Scene this case describes (scenes.tank.tank_scene); meta holds the case's
        name as ``scene`` and its text as ``case_toml``. CaseError where time.dt is
        above the stability limit at rest. settle_log: a callable for the progress lines
        of ``[start] settle``; settle_from: the file of an interrupted run of this case,
        whose settled start is read instead of relaxed again (packing.settle)."""
        from jaxsph.integrate import stable_dt
        from jaxsph.scenes.tank import tank_scene

        length, height, width = self.tank
        scene = tank_scene(
            scene=self.name, dim=self.dim, model=self.model, dx=self.dx, length=length,
            height=height, width=width, blocks=self.blocks, faces=self.faces,
            length_scale=self.length_scale, dt=self.dt, precision=self.precision,
            physics_overrides=self.physics, params=self.params, stabilise=self.stabilise,
            c0=self.c0, meta=dict(case_toml=self.text, case_file=self.source),
            obstacles=self.obstacles,
        )  # fmt: skip
        limit = min(stable_dt(scene.config, scene.params))
        if self.dt is not None and self.dt > limit:
            self.fail("time.dt", f"{self.dt:g} s is above the stability limit {limit:.3g} s")
        if self.settle:
            from jaxsph.packing import settle

            try:
                scene, _ = settle(scene, seed=self.settle_seed, log=settle_log,
                                  reuse=settle_from, densities=self.settle_densities)  # fmt: skip
            except ValueError as e:
                self.fail("start.settle", str(e))
        scene = with_arithmetic(scene, self.precision)  # a mixed scene settles in float64
        try:
            return scene.with_gauges(*self.gauges)
        except ValueError as e:
            self.fail("gauges", str(e))


def load(path: str) -> Case:
    """Read and check the case file at ``path`` (or a shipped case's file name)."""
    real = resolve(path)
    try:
        with open(real, encoding="utf-8") as fh:
            text = fh.read()
    except (OSError, UnicodeDecodeError) as e:
        raise CaseError(f"{path}: cannot read it: {e}") from None
    return loads(text, source=path)


def loads(text: str, *, source: str = "<case>") -> Case:
    """Check the case file ``text``; ``source`` names it in error messages."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise CaseError(f"{source}: not valid TOML: {e}") from None
    top = _Table(source, "", data)
    case = top.sub("case")
    name = case.take("name", _scene_name, default=os.path.splitext(os.path.basename(source))[0])
    description = case.take("description", _string, default="")
    tank = top.sub("tank", required=True)
    dim = tank.take("dim", _integer(choices=(2, 3)), required=True)
    length = tank.take("length", _number(), required=True)
    height = tank.take("height", _number(), required=True)
    if dim == 3:
        width = tank.take("width", _number(), required=True)
    else:
        width = 0.0
        if "width" in tank.items:
            tank.fail("only a 3D tank (dim = 3) has a width", "width")
    faces = _faces(tank.sub("faces"), dim)
    tank.done(("dim", "length", "height", "width", "faces"))
    boxes = _boxes(top, "fluid", dim=dim, required=True)
    obstacles = _boxes(top, "obstacle", dim=dim)
    length_scale = case.take("length_scale", _number(), default=boxes[0].size[0])
    case.done(("name", "description", "length_scale"))

    res = top.sub("resolution", required=True)
    named = {"length_scale": length_scale, "tank.length": length, "tank.height": height}
    if dim == 3:
        named["tank.width"] = width
    dx = res.take("dx", _number())
    particles = res.take("particles", _integer(minimum=2))
    across = res.take("across", _choice(tuple(named)), default="length_scale")
    if (dx is None) == (particles is None):
        res.fail("give either dx (m) or particles (across a named length), not "
                 + ("both" if dx is not None else "neither"))  # fmt: skip
    if dx is None:
        dx = named[across] / particles
    res.done(("dx", "particles", "across"))

    length, height, width = (snap(v, dx) for v in (length, height, width))
    extent = (length, height, width)[:dim]
    blocks = [_lattice_box(source, f"fluid[{i}]", b, dx=dx, extent=extent)
              for i, b in enumerate(boxes)]  # fmt: skip
    solids = [_lattice_box(source, f"obstacle[{i}]", b, dx=dx, extent=extent)
              for i, b in enumerate(obstacles)]  # fmt: skip
    # An obstacle may stand in a block: it is cut out of the water.
    _no_overlap(source, [(f"fluid[{i}]", b) for i, b in enumerate(blocks)])
    _no_overlap(source, [(f"obstacle[{i}]", b) for i, b in enumerate(solids)])

    model, stabilise, precision, params, physics, c0 = _model(top.sub("model"))
    time = top.sub("time", required=True)
    t_end = time.take("t_end", _number(), required=True)
    dt = time.take("dt", _number())
    save_every = time.take("save_every", _number(), default=DEFAULT_SAVE_EVERY)
    if save_every > t_end:
        time.fail(f"{save_every:g} s must not exceed time.t_end = {t_end:g} s", "save_every")
    time.done(("t_end", "dt", "save_every"))
    n_fluid = sum(math.prod(b.counts(dx)) for b in blocks)
    gauges = _gauges(top, dim=dim, extent=extent, n_fluid=n_fluid)
    start = top.sub("start")
    settle = start.take("settle", _boolean, default=False)
    settle_seed = start.take("seed", _integer(minimum=0), default=0)
    settle_densities = start.take("densities", _choice(DENSITIES), default=None)
    if settle_densities is not None and not settle:
        start.fail("needs settle = true", "densities")
    settle_densities = settle_densities or DEFAULT_DENSITIES
    start.done(("settle", "seed", "densities"))
    top.done(("case", "tank", "fluid", "obstacle", "model", "resolution", "time", "gauges",
              "start"))  # fmt: skip
    return Case(
        source=source, text=text, name=name, description=description, dim=dim,
        tank=(length, height, width), faces=faces, blocks=tuple(blocks),
        length_scale=length_scale, model=model, stabilise=stabilise, precision=precision,
        params=params, physics=physics, c0=c0, dx=dx, dt=dt, t_end=t_end,
        save_every=save_every, gauges=gauges, obstacles=tuple(solids), settle=settle,
        settle_seed=settle_seed, settle_densities=settle_densities,
    )  # fmt: skip


def _scene_name(v):
    _string(v)
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", v):
        raise _Bad(f"must be letters, digits, '-', '_' or '.', not {v!r}")
    return v


def _faces(t: _Table, dim: int) -> dict:
    names = tuple(FACES) if dim == 3 else FACES_2D
    kinds = {}
    for face in names:
        kinds[face] = t.take(face, _face_kind(face), default=FACES[face][0])
    for face in t.items:
        if face in FACES:
            t.fail("only a 3D tank (dim = 3) has front and back faces", face)
    t.done(names)
    return kinds


#: Why a face cannot be what FACES leaves out.
_FACE_LIMITS = {
    "top": "the top is open: the mirror walls take no lid",
    "front": "across z the tank's faces are slip mirror planes only",
    "back": "across z the tank's faces are slip mirror planes only",
}


def _face_kind(face: str):
    allowed = FACES[face]
    reason = _FACE_LIMITS.get(face, "an open side or bed needs an outflow, which jaxsph lacks")

    def check(v):
        _choice(("no-slip", "slip", "open"))(v)
        if v not in allowed:
            raise _Bad(f"cannot be {v!r} ({reason}); choose {' or '.join(map(repr, allowed))}")
        return v

    return check


def _boxes(top: _Table, name: str, *, dim: int, required: bool = False) -> list[Box]:
    items = top.items.pop(name, None)
    if items is None:
        if required:
            top.fail("is missing: give at least one [[fluid]] block", name)
        return []
    if not isinstance(items, list) or not all(isinstance(b, dict) for b in items):
        top.fail(f"must be an array of tables ([[{name}]]), not {_kind(items)}", name)
    boxes = []
    for i, item in enumerate(items):
        t = _Table(top.source, f"{name}[{i}]", item)
        lo = t.take("position", _vector(dim), default=(0.0,) * dim)
        size = t.take("size", _vector(dim, positive=True), required=True)
        t.done(("position", "size"))
        boxes.append(Box(lo, size))
    return boxes


def _lattice_box(source: str, key: str, box: Box, *, dx: float, extent) -> Block:
    """A block or an obstacle on the lattice (tank.lattice_block), CaseError naming
    ``key`` otherwise."""
    try:
        return lattice_block(box.lo, box.size, dx=dx, extent=extent)
    except BoxError as e:
        raise CaseError(f"{source}: {key}{'.' + e.field if e.field else ''}: {e}") from None


def _no_overlap(source: str, boxes) -> None:
    """CaseError where two of the (key, Block) boxes share a volume (touching is fine)."""
    for i, (key, a) in enumerate(boxes):
        for other, b in boxes[:i]:
            pairs = zip(a.lo, a.size, b.lo, b.size, strict=True)
            if all(min(p + s, q + t) - max(p, q) > 1e-9 for p, s, q, t in pairs):
                raise CaseError(f"{source}: {key}: overlaps {other}")


def _gauges(top: _Table, *, dim: int, extent, n_fluid: int) -> tuple:
    """The [gauges] table: {name: {kind, ...}} in the order of the file."""
    from jaxsph.gauges import KINDS, Front, Height, Pressure
    from jaxsph.observables import FRONTS

    table = top.sub("gauges")
    gauges = []
    for name in list(table.items):
        if not re.fullmatch(r"[A-Za-z0-9_-]+", name):
            table.fail("a gauge's name is letters, digits, '_' and '-'", repr(name))
        g = table.sub(name, required=True)
        kind = g.take("kind", _choice(KINDS), required=True)
        if kind == "front":
            axes = ("x", "y", "z")[:dim]
            axis = axes.index(g.take("axis", _choice(axes), default="x"))
            direction = g.take("direction", _integer(choices=(1, -1)), default=1)
            definition = g.take("definition", _choice(FRONTS), default="soft")
            tau_dx = g.take("tau_dx", _number(strict=False), default=0.5)
            count = g.take("count", _integer(minimum=1), default=0)
            if definition == "quantile" and not 1 <= count <= n_fluid:
                g.fail(f"a quantile front needs 1 <= count <= {n_fluid} (the particles)", "count")
            g.done(("kind", "axis", "direction", "definition", "tau_dx", "count"))
            gauges.append(Front(name=name, axis=axis, direction=direction,
                                definition=definition, tau_dx=tau_dx, count=count))  # fmt: skip
            continue
        position = g.take("position", _vector(dim), required=True)
        for a, (v, hi) in enumerate(zip(position, extent, strict=True)):
            if not 0.0 <= v <= hi:
                g.fail(f"{'xyz'[a]} = {v:g} m is outside the tank (0 to {hi:g} m)", "position")
        if kind == "pressure":
            g.done(("kind", "position"))
            gauges.append(Pressure(name=name, position=position))
            continue
        top_y = g.take("top", _number(minimum=position[1]), default=extent[1])
        g.done(("kind", "position", "top"))
        gauges.append(Height(name=name, position=position, top=top_y))
    return tuple(gauges)


def _model(t: _Table):
    from jaxsph.state import CONTINUITY, DENSITY_DIFFUSION, INTEGRATOR, MODELS, OBSTACLE

    model = t.take("name", _choice(MODELS), default="les")
    stabilise = t.take("stabilise", _boolean, default=False)
    precision = t.take("precision", _choice(PRECISIONS), default="float32")
    c0 = t.take("c0", _number())
    params = {}
    for name in PARAMS:
        v = t.take(name, _number(strict=False))
        if v is not None:
            params[name] = v
    p = t.sub("physics")
    checks = dict(
        viscosity=_choice(("pi", "morris", "none")),
        visc_pairs=_choice(("approaching", "all")),
        density_diffusion=_choice(DENSITY_DIFFUSION), continuity=_choice(CONTINUITY),
        obstacle=_choice(OBSTACLE), integrator=_choice(INTEGRATOR),
        artificial=_boolean, xsph=_boolean, les=_boolean, wall_friction=_boolean,
        gravity=_boolean, wall_shear=_boolean, obstacle_backstop=_boolean,
    )  # fmt: skip
    physics = {}
    for name, check in checks.items():
        v = p.take(name, check)
        if v is not None:
            physics[name] = v
    p.done(tuple(checks))
    if physics.get("wall_shear") and not physics.get("les", model == "les"):
        p.fail("acts on the eddy viscosity: needs model.name = 'les'", "wall_shear")
    if physics.get("continuity") == "xsph" and not physics.get("xsph", model != "sph"):
        p.fail("uses the XSPH velocity: needs model.name = 'xsph' or 'les'", "continuity")
    t.done(("name", "stabilise", "precision", "c0", *PARAMS, "physics"))
    return model, stabilise, precision, params, physics, c0
