"""Tracking network cases (Chapter 7): ``[tracking]`` (interaction-oriented subsystems (7.1)-(7.4)) and ``[robots]``
(a fleet of unicycles behind the linearising loop, expanded into (7.52) subsystems with pairwise collision rows).

Every malformed value is an :class:`InputError` naming its field.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .._checks import InputError, as_int, as_scalar, check_probability
from ..network import CollisionPair, CouplingConstraint, InteractionNetwork, OutputCoupling, TrackingSubsystem

TRACKING_KEYS = {"tau", "goal_tolerance", "deadlock_window_s", "deadlock_motion", "agents", "couplings", "constraints",
                 "noise", "p_state", "p_input"}
AGENT_KEYS = {"name", "A", "B", "C", "Cz", "Dz", "E", "x_lower", "x_upper", "u_lower", "u_upper", "x0", "setpoints",
              "W"}
ROBOT_KEYS = {"area", "tau", "radius", "v_max", "a_max", "substeps", "v_min", "goal_tolerance", "deadlock_window_s",
              "deadlock_motion", "fleet", "pair_rotation", "plant", "noise", "u_max", "p_input", "p_pair", "faces",
              "comm_range", "message_loss", "obstacles", "p_obstacle", "circle", "point", "margin", "stale_share",
              "swirl", "swirl_radius"}
FLEET_KEYS = {"name", "start", "goal", "heading", "radius", "setpoints"}
CIRCLE_KEYS = {"robots", "radius", "centre"}
DESIGN_KEYS = ("T", "gamma", "epsilon", "reference_weight", "z_fraction", "terminal_share", "gain_R")


@dataclass(frozen=True, eq=False)
class TrackingSpec:
    """A parsed tracking case: the network, where it starts, its set-points, the plant and the detectors."""

    network: InteractionNetwork
    x0: np.ndarray
    setpoints: tuple
    plant: str = "linear"
    tau: float = 1.0
    substeps: int = 20
    heading0: tuple = ()
    v_min: float = 0.5
    goal_tolerance: float = 1.0
    deadlock_window: int = 10
    deadlock_motion: float = 0.5
    design: dict = field(default_factory=dict)
    area: tuple | None = None
    fleet: dict | None = None         # robots: the Chapter 8 options (noise, chance levels, obstacles, radio)
    stochastic: dict | None = None    # [tracking] under noise (Chapter 8, §8.1-8.2): W per agent, p_state, p_input

    @property
    def y0(self) -> np.ndarray:
        _, _, C = self.network.collective()
        return C @ self.x0


def _mat(where, v):
    try:
        a = np.array(v, dtype=float)
    except (TypeError, ValueError):
        raise InputError(where, "must be a matrix of numbers (a list of rows)") from None
    if a.ndim == 1:
        a = a[None, :] if a.size else a.reshape(0, 0)
    if a.ndim != 2 or not np.all(np.isfinite(a)) or np.abs(a).max(initial=0) > 1e100:
        raise InputError(where, "must be a finite matrix of numbers (a list of rows)")
    return a


def _vec(where, v, size=None):
    if isinstance(v, bool) or isinstance(v, str) or isinstance(v, dict):
        raise InputError(where, "must be a list of numbers")
    try:
        a = np.array(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(where, "must be a list of numbers") from None
    if not np.all(np.isfinite(a)) or np.abs(a).max(initial=0) > 1e100:
        raise InputError(where, "must hold finite numbers")
    if size is not None and a.size != size:
        raise InputError(where, f"must have {size} entries, has {a.size}")
    return a


def _keys(t, allowed, where):
    if not isinstance(t, dict):
        raise InputError(where, "must be a table")
    extra = sorted(set(t) - allowed)
    if extra:
        raise InputError(f"{where}.{extra[0]}", f"unknown key; allowed: {', '.join(sorted(allowed))}")


def _prefixed(where, build):
    try:
        return build()
    except InputError as err:
        raise InputError(f"{where}.{err.where}", err.what) from None


def _setpoints(where, items, p, steps_hint=None):
    if not isinstance(items, list) or not items:
        raise InputError(where, "give a list of {from = step, y = [...]} tables, the first from step 0")
    out = []
    for k, it in enumerate(items):
        w = f"{where}[{k}]"
        _keys(it, {"from", "y"}, w)
        start = as_int(f"{w}.from", it.get("from", 0), minimum=0, maximum=10_000_000)
        if "y" not in it:
            raise InputError(f"{w}.y", "missing")
        out.append((start, tuple(_vec(f"{w}.y", it["y"], p).tolist())))
    if out[0][0] != 0 or any(b[0] <= a[0] for a, b in zip(out, out[1:])):
        raise InputError(where, "the first set-point starts at step 0 and the steps increase")
    return tuple(out)


def parse_tracking(data: dict) -> TrackingSpec:
    """``[tracking]`` or ``[robots]`` of a case document (the controller table gives the design's weights)."""
    if "robots" in data:
        return _parse_robots(data["robots"])
    t = data["tracking"]
    _keys(t, TRACKING_KEYS, "tracking")
    items = t.get("agents")
    if not isinstance(items, list) or not items:
        raise InputError("tracking.agents", "give at least one [[tracking.agents]] table")
    agents, x0, sps, Ws = [], [], [], []
    for k, a in enumerate(items):
        w = f"tracking.agents[{k}]"
        _keys(a, AGENT_KEYS, w)
        for key in ("name", "A", "B", "C", "x_lower", "x_upper", "u_lower", "u_upper"):
            if key not in a:
                raise InputError(f"{w}.{key}", "missing")
        mats = {key: _mat(f"{w}.{key}", a[key]) for key in ("A", "B", "C", "Cz", "Dz", "E") if key in a}
        vecs = {key: _vec(f"{w}.{key}", a[key]) for key in ("x_lower", "x_upper", "u_lower", "u_upper")}
        sub = _prefixed(w, lambda a=a, mats=mats, vecs=vecs: TrackingSubsystem(a["name"], **mats, **vecs))
        agents.append(sub)
        if "W" in a or "noise" in t:
            Ws.append(_noise(f"{w}.W" if "W" in a else "tracking.noise", a.get("W", t.get("noise")), sub.n))
        x0.append(_vec(f"{w}.x0", a.get("x0", np.zeros(sub.n)), sub.n))
        sps.append(_setpoints(f"{w}.setpoints", a.get("setpoints"), sub.p))
    couplings = []
    for k, c in enumerate(t.get("couplings", [])):
        w = f"tracking.couplings[{k}]"
        _keys(c, {"to", "from", "L"}, w)
        if "L" not in c:
            raise InputError(f"{w}.L", "missing")
        couplings.append(OutputCoupling(str(c.get("to")), str(c.get("from")), _mat(f"{w}.L", c["L"])))
    cons = []
    for k, c in enumerate(t.get("constraints", [])):
        w = f"tracking.constraints[{k}]"
        _keys(c, {"H", "l", "name", "p"}, w)
        if not isinstance(c.get("H"), dict):
            raise InputError(f"{w}.H", "must be a table {agent = [row]}")
        pc = check_probability(f"{w}.p", c["p"]) if "p" in c else 0.0
        cons.append(CouplingConstraint({str(n): _vec(f"{w}.H.{n}", r) for n, r in c["H"].items()},
                                       as_scalar(f"{w}.l", c.get("l")), str(c.get("name", f"coupling {k}")), pc))
    net = _prefixed("tracking", lambda: InteractionNetwork(tuple(agents), tuple(couplings), tuple(cons)))
    tau = as_scalar("tracking.tau", t.get("tau", 1.0), positive=True)
    stochastic = None
    if Ws:
        if len(Ws) != len(agents):
            raise InputError("tracking.noise", "give the noise of every agent (tracking.noise, or W in each agent)")
        missing = [k for k, c in enumerate(cons) if c.p <= 0]
        if missing:
            raise InputError(f"tracking.constraints[{missing[0]}].p", "a case with noise needs the allowed violation "
                             "probability p of every coupling constraint (8.3c)")
        stochastic = {"W": Ws, "p_state": check_probability("tracking.p_state", t.get("p_state", 0.1)),
                      "p_input": check_probability("tracking.p_input", t.get("p_input", 0.1))}
    elif "p_state" in t or "p_input" in t:
        raise InputError("tracking.noise", "p_state and p_input are chance levels: give the noise (tracking.noise)")
    return TrackingSpec(net, np.concatenate(x0), tuple(sps), "linear", tau, stochastic=stochastic,
                        goal_tolerance=as_scalar("tracking.goal_tolerance", t.get("goal_tolerance", 0.02), positive=True),
                        deadlock_window=max(1, int(round(as_scalar("tracking.deadlock_window_s",
                                                                   t.get("deadlock_window_s", 20 * tau), positive=True) / tau))),
                        deadlock_motion=as_scalar("tracking.deadlock_motion", t.get("deadlock_motion", 0.005), positive=True))


def unicycle_model(tau: float):
    """(A, B, C) of (7.52): two double integrators sampled at tau, outputs the position."""
    A = np.array([[1, tau, 0, 0], [0, 1, 0, 0], [0, 0, 1, tau], [0, 0, 0, 1]], dtype=float)
    B = np.array([[tau ** 2 / 2, 0], [tau, 0], [0, tau ** 2 / 2], [0, tau]], dtype=float)
    C = np.array([[1, 0, 0, 0], [0, 0, 1, 0]], dtype=float)
    return A, B, C


def circle_fleet(c) -> list[dict]:
    """``[robots.circle]``: n robots evenly on a circle, each going to the antipodal point."""
    _keys(c, CIRCLE_KEYS, "robots.circle")
    n = as_int("robots.circle.robots", c.get("robots"), minimum=2, maximum=4096)
    rc = as_scalar("robots.circle.radius", c.get("radius"), positive=True)
    centre = _vec("robots.circle.centre", c.get("centre", [0.0, 0.0]), 2)
    ang = 2 * np.pi * np.arange(n) / n
    pts = centre + rc * np.column_stack([np.cos(ang), np.sin(ang)])
    return [{"name": f"r{k + 1}", "start": pts[k].tolist(), "goal": pts[(k + n // 2) % n].tolist() if n % 2 == 0
             else (2 * centre - pts[k]).tolist()} for k in range(n)]


def _noise(where, v, n=4) -> np.ndarray:
    if np.ndim(v) == 0:
        s = as_scalar(where, v, nonnegative=True)
        return s * np.eye(n)
    if np.ndim(v) == 1:
        d = _vec(where, v, n)
        if np.any(d < 0):
            raise InputError(where, "a diagonal covariance needs entries >= 0")
        return np.diag(d)
    from .._checks import check_covariance

    return check_covariance(where, _mat(where, v), n)


def _parse_robots(r) -> TrackingSpec:
    _keys(r, ROBOT_KEYS, "robots")
    tau = as_scalar("robots.tau", r.get("tau", 0.5), positive=True)
    area = _vec("robots.area", r["area"], 2) if "area" in r else None
    if area is not None and np.any(area <= 0):
        raise InputError("robots.area", "width and height must be > 0")
    v_max = as_scalar("robots.v_max", r.get("v_max", 8.0), positive=True)
    a_max = as_scalar("robots.a_max", r.get("a_max", 10.0), positive=True)
    radius = r.get("radius", 3.75)
    point = r.get("point", False)
    if not isinstance(point, bool):
        raise InputError("robots.point", "must be true or false")
    if "circle" in r:
        if "fleet" in r:
            raise InputError("robots.circle", "give [robots.circle] or [[robots.fleet]], not both")
        fleet = circle_fleet(r["circle"])
    else:
        fleet = r.get("fleet")
    if not isinstance(fleet, list) or not fleet:
        raise InputError("robots.fleet", "give at least one [[robots.fleet]] robot")
    A, B, C = unicycle_model(tau)
    obstacles = []
    for k, o in enumerate(r.get("obstacles", [])):
        w = f"robots.obstacles[{k}]"
        _keys(o, {"centre", "radius"}, w)
        orad = as_scalar(f"{w}.radius", o.get("radius"), positive=True)
        obstacles.append((_vec(f"{w}.centre", o.get("centre"), 2), orad))
    agents, x0, sps, heads, radii, starts = [], [], [], [], {}, []
    big = np.array([1e9, 1e9])
    for k, f in enumerate(fleet):
        w = f"robots.fleet[{k}]"
        _keys(f, FLEET_KEYS, w)
        name = f.get("name", f"r{k + 1}")
        if not isinstance(name, str) or not name:
            raise InputError(f"{w}.name", "must be a non-empty string")
        rad = as_scalar(f"{w}.radius", f.get("radius", radius))
        if rad <= 0 and not (point and rad == 0):
            raise InputError(f"{w}.radius", "a robot radius must be > 0 (a point robot: radius = 0 with point = true)")
        start = _vec(f"{w}.start", f.get("start"), 2)
        if "setpoints" in f:
            sp = _setpoints(f"{w}.setpoints", f["setpoints"], 2)
        else:
            sp = ((0, tuple(_vec(f"{w}.goal", f.get("goal"), 2).tolist())),)
        box = area if area is not None else big
        for pos, where in [(start, f"{w}.start")] + [(np.array(y), f"{w}.goal") for _, y in sp]:
            if area is not None and (np.any(pos < rad) or np.any(pos > box - rad)):
                raise InputError(where, f"robot {name!r} (radius {rad:g}) must lie inside the {area[0]:g} x "
                                 f"{area[1]:g} area")
            for h, (c, orad) in enumerate(obstacles):
                if np.hypot(*(pos - c)) < rad + orad:
                    raise InputError(where, f"robot {name!r} at {pos.tolist()} lies inside obstacle {h + 1}")
        for j, (other, orad) in enumerate(starts):
            if np.hypot(*(start - other)) < max(rad + orad, 1e-9):
                raise InputError(f"{w}.start", f"robot {name!r} overlaps robot {agents[j].name!r} at the start")
        starts.append((start, rad))
        lower = [rad, -v_max, rad, -v_max] if area is not None else [-1e9, -v_max, -1e9, -v_max]
        upper = [box[0] - rad, v_max, box[1] - rad, v_max]
        agents.append(_prefixed(w, lambda name=name, lower=lower, upper=upper: TrackingSubsystem(
            name, A, B, C, lower, upper, [-a_max, -a_max], [a_max, a_max])))
        radii[name] = max(rad, 1e-12)
        x0.append([start[0], 0.0, start[1], 0.0])
        sps.append(sp)
        goal = np.array(sp[0][1])
        heads.append(as_scalar(f"{w}.heading", f.get("heading", float(np.arctan2(*(goal - start)[::-1])))))
    names = [a.name for a in agents]
    pairs = tuple(CollisionPair(a, b) for i, a in enumerate(names) for b in names[i + 1:])
    net = _prefixed("robots", lambda: InteractionNetwork(tuple(agents), pairs=pairs, radii=radii))
    share = as_scalar("robots.pair_rotation", r.get("pair_rotation", 1.0), positive=True)
    plant = r.get("plant", "unicycle")
    if plant not in ("unicycle", "linear"):
        raise InputError("robots.plant", f"must be 'unicycle' (7.49) or 'linear' (the model (7.52)), got {plant!r}")
    fleet_opts = {"W": _noise("robots.noise", r.get("noise", 0.0)),
                  "u_max": as_scalar("robots.u_max", r.get("u_max", a_max), positive=True),
                  "p_input": r.get("p_input", 0.1), "p_pair": r.get("p_pair", 0.3),
                  "p_obstacle": r.get("p_obstacle", 0.2), "faces": r.get("faces", 16),
                  "comm_range": (float("inf") if "comm_range" not in r
                                 else as_scalar("robots.comm_range", r["comm_range"], positive=True)),
                  "message_loss": as_scalar("robots.message_loss", r.get("message_loss", 0.0), nonnegative=True),
                  "obstacles": obstacles, "radii": [max(radii[n], 0.0) if not point else 0.0 for n in names],
                  "margin": as_scalar("robots.margin", r.get("margin", 0.0), nonnegative=True),
                  "stale_share": as_scalar("robots.stale_share", r.get("stale_share", 0.0), nonnegative=True),
                  "swirl": as_scalar("robots.swirl", r.get("swirl", 0.0)),
                  "swirl_radius": as_scalar("robots.swirl_radius", r.get("swirl_radius", 10.0), nonnegative=True)}
    if abs(fleet_opts["swirl"]) >= 90:
        raise InputError("robots.swirl", "the right-hand rule's angle lies in (-90, 90) degrees (0: aim at the "
                         f"set-point, as the thesis), got {fleet_opts['swirl']:g}")
    if fleet_opts["stale_share"] > 0.5:
        raise InputError("robots.stale_share", "the share of a pair's slack taken against an older plan lies in "
                         f"[0, 0.5] (0.5: as if the plan were new), got {fleet_opts['stale_share']:g}")
    if fleet_opts["message_loss"] >= 1:
        raise InputError("robots.message_loss", "a probability of losing a message must lie in [0, 1)")
    for key in ("p_input", "p_pair", "p_obstacle"):
        from .._checks import check_probability

        fleet_opts[key] = check_probability(f"robots.{key}", fleet_opts[key])
    fleet_opts["faces"] = as_int("robots.faces", fleet_opts["faces"], minimum=3, maximum=4096)
    return TrackingSpec(net, np.array(x0, dtype=float).ravel(), tuple(sps), plant, tau,
                        substeps=as_int("robots.substeps", r.get("substeps", 20), minimum=1, maximum=10_000),
                        heading0=tuple(heads), v_min=as_scalar("robots.v_min", r.get("v_min", 0.5), positive=True),
                        goal_tolerance=as_scalar("robots.goal_tolerance", r.get("goal_tolerance", 1.0), positive=True),
                        deadlock_window=max(1, int(round(as_scalar("robots.deadlock_window_s",
                                                                   r.get("deadlock_window_s", 10.0), positive=True) / tau))),
                        deadlock_motion=as_scalar("robots.deadlock_motion", r.get("deadlock_motion", 0.5), positive=True),
                        design={"pair_rotation": share}, area=None if area is None else tuple(area.tolist()),
                        fleet=fleet_opts)


def design_options(controller: dict) -> dict:
    """The dpc design's keyword arguments from ``[controller]``."""
    out = {}
    for key in DESIGN_KEYS:
        if key in controller:
            v = controller[key]
            out[key] = v if key in ("T", "gain_R") else as_scalar(f"controller.{key}", v)
    return out
