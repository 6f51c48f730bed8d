"""The relighting viewer's state: an edits list, an undo stack, and the widget callbacks.

The state *is* an edits list, the JSON contract of
:func:`geo_relight.envmap.parse_edits` (README, "Edits JSON"), so that what
the viewer saves, ``geo-relight relight DIR --edits edits.json`` renders
exactly. Every widget of :mod:`viewers.relight_view` calls one method here,
which turns the widget's value into a change of that list:

=========================  ===============================================================
widget                     method (what it changes)
=========================  ===============================================================
direction widget           :meth:`EditState.set_direction` (the selected cap's ``direction``)
radius slider              :meth:`EditState.set_radius` (the selected cap's ``radius_deg``)
intensity slider           :meth:`EditState.set_intensity` (the selected light's ``intensity``)
colour presets             :meth:`EditState.set_color` (the selected light's ``color``)
exposure, gamma sliders    :meth:`EditState.set_exposure`, :meth:`EditState.set_gamma`
                           (one trailing ``exposure`` / ``gamma`` edit, absent at 1)
picking a point            :meth:`EditState.place_point_light` (a new ``add_point_light``)
keys a / b / x / n / z     :meth:`add_light`, :meth:`add_remove_light`, :meth:`delete_selected`,
                           :meth:`select_next`, :meth:`undo`
=========================  ===============================================================

Without a selected light the sliders and the direction widget set the values
the next added light gets. Each method returns whether the edits list changed
(the viewer re-renders only then).

Undo: every change pushes the previous state, except that consecutive changes
of the same field of the same edit (a slider drag, the widget dragged) merge
into one step.

Values are rounded when they enter the list (directions and positions to
1e-4, radii to 0.01, intensities and gains to 1e-3): the list holds exactly
what its JSON holds, so the saved file reproduces the rendered image bit for
bit.
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["COLOR_PRESETS", "CAP_TYPES", "LIGHT_TYPES", "ViewerConfig", "EditState", "point_light_edit"]

#: Light colours offered by the preset control (linear RGB multipliers of the added radiance).
COLOR_PRESETS: dict[str, tuple[float, float, float]] = {
    "white": (1.0, 1.0, 1.0),
    "warm": (1.0, 0.8, 0.6),
    "tungsten": (1.0, 0.65, 0.35),
    "cool": (0.7, 0.8, 1.0),
    "red": (1.0, 0.25, 0.2),
}
#: Edits whose direction and radius the direction widget and the radius slider move.
CAP_TYPES = ("add_light", "remove_light")
#: Edits with an intensity and a colour.
LIGHT_TYPES = ("add_light", "add_point_light")
_SELECTABLE = CAP_TYPES + ("add_point_light",)


def _unit(v, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be 3 finite numbers, got {v!r}")
    n = float(np.linalg.norm(a))
    if n == 0.0:
        raise ValueError(f"{what} must be a nonzero vector, got {v!r}")
    return a / n


def _r(x: float, nd: int) -> float:
    return float(round(float(x), nd))


def _vec(v, nd: int = 4) -> list[float]:
    return [_r(c, nd) + 0.0 for c in v]  # + 0.0: no -0.0 in the JSON


def _positive(v, what: str, *, allow_zero: bool = False) -> float:
    x = float(v)
    if not math.isfinite(x) or x < 0 or (x == 0 and not allow_zero):
        raise ValueError(f"{what} must be a {'non-negative' if allow_zero else 'positive'} number, got {v!r}")
    return x


@dataclass(frozen=True)
class ViewerConfig:
    """Defaults of the viewer's controls.

    Attributes
    ----------
    direction : (3,) float
        Direction of the first cap light (camera frame, toward the light).
    radius_deg : float
        Cap radius of new cap lights, degrees (``add_light.radius_deg``).
    intensity : float
        Intensity of new lights (``add_light``: multiples of the
        environment's mean radiance).
    color : str
        Preset name of new lights' colour (:data:`COLOR_PRESETS`).
    point_offset_m : float
        A picked point light is placed this far off the surface along its
        normal, metres.
    point_radius_m : float
        ``radius_m`` of picked point lights (the soft light's sphere), metres.
    radius_range, intensity_range, exposure_range, gamma_range : (float, float)
        Slider ranges.
    """

    direction: tuple[float, float, float] = (0.0, -1.0, 0.3)
    radius_deg: float = 30.0
    intensity: float = 6.0
    color: str = "white"
    point_offset_m: float = 0.3
    point_radius_m: float = 0.05
    radius_range: tuple[float, float] = (2.0, 90.0)
    intensity_range: tuple[float, float] = (0.0, 30.0)
    exposure_range: tuple[float, float] = (0.1, 8.0)
    gamma_range: tuple[float, float] = (0.3, 2.0)

    def __post_init__(self):
        _unit(self.direction, "direction")
        if self.color not in COLOR_PRESETS:
            raise ValueError(f"color must be one of {list(COLOR_PRESETS)}, got {self.color!r}")
        for name in ("radius_deg", "point_offset_m", "point_radius_m"):
            _positive(getattr(self, name), name)
        _positive(self.intensity, "intensity", allow_zero=True)


def point_light_edit(point, normal, *, offset_m: float, intensity: float, color=(1.0, 1.0, 1.0),
                     radius_m: float = 0.05) -> dict:
    """The ``add_point_light`` edit for a light placed off a surface point.

    Parameters
    ----------
    point : (3,) float
        The picked surface point, metres, camera frame.
    normal : (3,) float
        Its normal (facing the camera by the project's convention); need not
        be unit length.
    offset_m : float
        Distance of the light from the surface along the normal, metres.
    intensity : float
    color : (3,) float
    radius_m : float
        Radius of the spherical light, metres.

    Returns
    -------
    edit : dict
        ``{"type": "add_point_light", "position": point + offset_m * n,
        "intensity": ..., "color": ..., "radius_m": ...}`` with ``n`` the unit
        normal; the position is rounded to 0.1 mm.
    """
    p = np.asarray(point, dtype=np.float64).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"point must be 3 finite numbers (metres, camera frame), got {point!r}")
    n = _unit(normal, "normal (of the picked point; zero means the point has no normal)")
    off = _positive(offset_m, "offset_m")
    return {
        "type": "add_point_light",
        "position": _vec(p + off * n),
        "intensity": _r(_positive(intensity, "intensity", allow_zero=True), 3),
        "color": _vec(color, 3),
        "radius_m": _r(_positive(radius_m, "radius_m"), 4),
    }


@dataclass
class _Snapshot:
    ops: list
    exposure: float
    gamma: float
    selected: int | None


class EditState:
    """An edits list being edited, with an undo stack (see the module docstring).

    Parameters
    ----------
    edits : list of dict, optional
        Initial edits (e.g. a loaded ``edits.json``). A trailing
        ``exposure`` and/or ``gamma`` edit (in that order) becomes the
        exposure / gamma slider; :attr:`edits` gives the same list back.
    config : ViewerConfig
    """

    def __init__(self, edits=(), config: ViewerConfig | None = None):
        self.config = ViewerConfig() if config is None else config
        ops = []
        for i, e in enumerate(edits):
            if not isinstance(e, dict) or not isinstance(e.get("type"), str):
                raise ValueError(f"edit {i}: expected a JSON object with a 'type' field, got {e!r}")
            ops.append(copy.deepcopy(e))
        self.gamma = 1.0
        self.exposure = 1.0
        if ops and ops[-1]["type"] == "gamma" and set(ops[-1]) == {"type", "gamma"}:
            self.gamma = float(ops.pop()["gamma"])
        if ops and ops[-1]["type"] == "exposure" and set(ops[-1]) == {"type", "gain"}:
            self.exposure = float(ops.pop()["gain"])
        self.ops: list[dict] = ops
        cfg = self.config
        self.direction = tuple(_vec(_unit(cfg.direction, "direction")))
        self.radius_deg = float(cfg.radius_deg)
        self.intensity = float(cfg.intensity)
        self.color = tuple(COLOR_PRESETS[cfg.color])
        self.color_name = cfg.color
        lights = [i for i, e in enumerate(ops) if e["type"] in _SELECTABLE]
        self.selected: int | None = lights[-1] if lights else None
        if self.selected is not None:  # the controls start at the selected light's values
            self.adopt(ops[self.selected])
        self._undo: list[_Snapshot] = []
        self._merge_key = None

    # ---- the list -------------------------------------------------------------------------------

    @property
    def edits(self) -> list[dict]:
        """The edits list (a copy): the lights and other operations, then exposure and gamma if not 1."""
        out = copy.deepcopy(self.ops)
        if self.exposure != 1.0:
            out.append({"type": "exposure", "gain": self.exposure})
        if self.gamma != 1.0:
            out.append({"type": "gamma", "gamma": self.gamma})
        return out

    def to_json(self) -> str:
        """The edits file's text (what :func:`geo_relight.envmap.parse_edits` reads)."""
        return json.dumps(self.edits, indent=2) + "\n"

    @property
    def selected_edit(self) -> dict | None:
        """The edit the sliders act on (a live reference; change it through the methods), or None."""
        return None if self.selected is None else self.ops[self.selected]

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    def _push(self, key=None) -> None:
        """Save the state before a change; changes with the same non-None ``key`` in a row merge."""
        if key is not None and key == self._merge_key:
            return
        self._undo.append(_Snapshot(copy.deepcopy(self.ops), self.exposure, self.gamma, self.selected))
        self._merge_key = key

    def _break_merge(self) -> None:
        self._merge_key = None

    def undo(self) -> bool:
        """Restore the state before the last change (key z)."""
        if not self._undo:
            return False
        s = self._undo.pop()
        self.ops, self.exposure, self.gamma, self.selected = s.ops, s.exposure, s.gamma, s.selected
        self._merge_key = None
        sel = self.selected_edit
        if sel is not None:  # the controls follow the restored selection
            self.adopt(sel)
        return True

    def adopt(self, e: dict) -> None:
        """Make the controls' values those of edit ``e`` (after a selection change or undo)."""
        if "direction" in e:
            try:
                self.direction = tuple(_vec(_unit(e["direction"], "direction")))
            except ValueError:  # an invalid loaded edit: the renderer reports it; the controls keep theirs
                pass
        if "radius_deg" in e:
            self.radius_deg = float(e["radius_deg"])
        if "intensity" in e:
            self.intensity = float(e["intensity"])
        if "color" in e:
            self.color = tuple(e["color"])
            self.color_name = next((k for k, v in COLOR_PRESETS.items() if tuple(v) == self.color), "custom")

    # ---- controls ---------------------------------------------------------------------------------

    def set_direction(self, direction) -> bool:
        """Direction widget: the selected cap's direction (or the next cap's); camera frame, toward the light."""
        d = tuple(_vec(_unit(direction, "direction")))
        self.direction = d
        sel = self.selected_edit
        if sel is None or sel["type"] not in CAP_TYPES or list(d) == sel["direction"]:
            return False
        self._push(("direction", self.selected))
        sel["direction"] = list(d)
        return True

    def set_radius(self, radius_deg: float) -> bool:
        """Radius slider: the selected cap's ``radius_deg`` (or the next cap's), degrees in (0, 180]."""
        r = _r(_positive(radius_deg, "radius_deg"), 2)
        if not 0 < r <= 180:
            raise ValueError(f"radius_deg must be in (0, 180] degrees, got {radius_deg!r}")
        self.radius_deg = r
        sel = self.selected_edit
        if sel is None or sel["type"] not in CAP_TYPES or sel["radius_deg"] == r:
            return False
        self._push(("radius", self.selected))
        sel["radius_deg"] = r
        return True

    def set_intensity(self, intensity: float) -> bool:
        """Intensity slider: the selected light's ``intensity`` (or the next light's), >= 0."""
        k = _r(_positive(intensity, "intensity", allow_zero=True), 3)
        self.intensity = k
        sel = self.selected_edit
        if sel is None or sel["type"] not in LIGHT_TYPES or sel.get("intensity") == k:
            return False
        self._push(("intensity", self.selected))
        sel["intensity"] = k
        return True

    def set_color(self, color) -> bool:
        """Colour presets: a preset name of :data:`COLOR_PRESETS` or an RGB triple, for the selected light."""
        if isinstance(color, str):
            if color not in COLOR_PRESETS:
                raise ValueError(f"color preset must be one of {list(COLOR_PRESETS)}, got {color!r}")
            name, rgb = color, COLOR_PRESETS[color]
        else:
            rgb = np.asarray(color, dtype=np.float64).reshape(-1)
            if rgb.shape != (3,) or not np.all(np.isfinite(rgb)) or rgb.min() < 0:
                raise ValueError(f"color must be a preset name or 3 numbers >= 0, got {color!r}")
            name = "custom"
        c = tuple(_vec(rgb, 3))
        self.color, self.color_name = c, name
        sel = self.selected_edit
        if sel is None or sel["type"] not in LIGHT_TYPES or sel.get("color", [1.0, 1.0, 1.0]) == list(c):
            return False
        self._push()
        self._break_merge()
        sel["color"] = list(c)
        return True

    def set_exposure(self, gain: float) -> bool:
        """Exposure slider: the trailing ``exposure`` edit's gain (> 0; 1 removes it)."""
        g = _r(_positive(gain, "gain"), 3)
        if g <= 0:
            raise ValueError(f"gain must be > 0, got {gain!r}")
        if g == self.exposure:
            return False
        self._push("exposure")
        self.exposure = g
        return True

    def set_gamma(self, gamma: float) -> bool:
        """Gamma slider: the trailing ``gamma`` edit (> 0; 1 removes it)."""
        g = _r(_positive(gamma, "gamma"), 3)
        if g <= 0:
            raise ValueError(f"gamma must be > 0, got {gamma!r}")
        if g == self.gamma:
            return False
        self._push("gamma")
        self.gamma = g
        return True

    # ---- keys and picking -------------------------------------------------------------------------

    def _append(self, edit: dict) -> bool:
        self._push()
        self._break_merge()
        self.ops.append(edit)
        self.selected = len(self.ops) - 1
        return True

    def add_light(self) -> bool:
        """Key a: a new ``add_light`` cap at the widget's direction with the current radius, intensity, colour."""
        return self._append({"type": "add_light", "direction": list(self.direction), "radius_deg": self.radius_deg,
                             "intensity": self.intensity, "color": list(self.color)})

    def add_remove_light(self) -> bool:
        """Key b: a new ``remove_light`` cap (radiance set to zero) at the widget's direction and radius."""
        return self._append({"type": "remove_light", "direction": list(self.direction),
                             "radius_deg": self.radius_deg})

    def place_point_light(self, point, normal) -> dict:
        """Picking: a new ``add_point_light`` ``config.point_offset_m`` off ``point`` along ``normal``.

        Returns the new edit (also appended and selected); see :func:`point_light_edit`.
        """
        e = point_light_edit(point, normal, offset_m=self.config.point_offset_m, intensity=self.intensity,
                             color=self.color, radius_m=self.config.point_radius_m)
        self._append(e)
        return copy.deepcopy(e)

    def delete_selected(self) -> bool:
        """Key x: remove the selected edit from the list (the previous light becomes the selection)."""
        if self.selected is None:
            return False
        self._push()
        self._break_merge()
        del self.ops[self.selected]
        before = [i for i, e in enumerate(self.ops) if e["type"] in _SELECTABLE and i < self.selected]
        after = [i for i, e in enumerate(self.ops) if e["type"] in _SELECTABLE]
        self.selected = before[-1] if before else (after[0] if after else None)
        if self.selected is not None:
            self.adopt(self.ops[self.selected])
        return True

    def select_next(self) -> bool:
        """Key n: select the next light edit (cycling); returns whether the selection changed."""
        lights = [i for i, e in enumerate(self.ops) if e["type"] in _SELECTABLE]
        if not lights:
            return False
        nxt = lights[0] if self.selected is None else next((i for i in lights if i > self.selected), lights[0])
        changed = nxt != self.selected
        self.selected = nxt
        self._break_merge()
        self.adopt(self.ops[nxt])
        return changed

    def describe(self, max_lines: int = 12) -> str:
        """One line per edit, the selected one marked with ``>`` (the viewer's edits panel)."""
        lines = []
        for i, e in enumerate(self.edits):
            mark = ">" if i == self.selected else " "
            t = e.get("type")
            if t in CAP_TYPES:
                d = ",".join(f"{v:+.2f}" for v in e["direction"])
                extra = f" k={e['intensity']:g}" if t == "add_light" else ""
                lines.append(f"{mark}{i} {t} ({d}) r={e['radius_deg']:g}{extra}")
            elif t == "add_point_light":
                p = ",".join(f"{v:+.2f}" for v in e["position"])
                lines.append(f"{mark}{i} point light ({p}) m k={e['intensity']:g}")
            elif t == "exposure":
                lines.append(f"{mark}{i} exposure {e['gain']:g}")
            elif t == "gamma":
                lines.append(f"{mark}{i} gamma {e['gamma']:g}")
            else:
                lines.append(f"{mark}{i} {t}")
        if len(lines) > max_lines:
            lines = lines[: max_lines - 1] + [f"  ... {len(lines) - max_lines + 1} more"]
        return "\n".join(lines) if lines else "(no edits: a adds a light, p on the cloud a point light)"
