"""Model configuration: every open modelling choice of SPEC.md (sections 1, 6, 7) as a named option.

One frozen dataclass, :class:`ModelConfig`, carries the physical parameter set, friction, torque
limit, controller phase rule, saturation placement, the sampled-data controller rate, integrator
settings and time limit. It is hashable and serialisable (JSON) so that meshes and policy tables
can record which model they were built from (:meth:`ModelConfig.model_hash`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path

PARAMETER_SETS = {
    # RABBIT hardware set (Chevallereau et al. 2003; Westervelt et al. 2007). COM offsets are
    # measured from the proximal joint: hip for torso and femurs, knee for tibias.
    "rabbit": dict(m_torso=12.0, L_torso=0.625, I_torso=1.33, c_torso=0.24,
                   m_femur=6.8, L_femur=0.40, I_femur=0.47, c_femur=0.11,
                   m_tibia=3.2, L_tibia=0.40, I_tibia=0.20, c_tibia=0.24),
    # Identified reading (issue F, docs/model_identification.md): the RABBIT set with the tibia's
    # published COM offset (0.24 m) measured from the foot, i.e. 0.16 m from the knee. The only
    # reading of the published numbers under which both controllers walk stably on flat ground.
    "rabbit_tibia_distal": dict(m_torso=12.0, L_torso=0.625, I_torso=1.33, c_torso=0.24,
                                m_femur=6.8, L_femur=0.40, I_femur=0.47, c_femur=0.11,
                                m_tibia=3.2, L_tibia=0.40, I_tibia=0.20, c_tibia=0.16),
    # The parameter set of the HZD papers (Westervelt, Grizzle, Koditschek 2003).
    "hzd": dict(m_torso=20.0, L_torso=0.625, I_torso=2.22, c_torso=0.20,
                m_femur=6.8, L_femur=0.40, I_femur=1.08, c_femur=0.163,
                m_tibia=3.2, L_tibia=0.40, I_tibia=0.93, c_tibia=0.128),
}
PARAMETER_NAMES = tuple(PARAMETER_SETS["rabbit"])
DEFAULT_PARAMETER_SET = "rabbit_tibia_distal"
"""The default model's parameter set (issue F); ``"rabbit"`` is the literal published set."""
_PARAM_LINK = {name: name.split("_", 1)[1] for name in PARAMETER_NAMES}  # "c_tibia" -> "tibia"
PHASE_RULES = ("walking", "literal")
SATURATIONS = ("clip", "none")
IMPACT_GROUNDS = ("struck", "next")
FRICTION_CHECKS = ("dense", "off")
SLIDING_LAWS = ("implicit", "explicit")
REFLECTED_ROTOR_INERTIA = 50.0**2 * 3.32e-4  # kg m^2, gear ratio 50, rotor 3.32e-4 kg m^2
# Posture validity defaults (issue V; docs/model_identification.md, "Posture and joint ranges").
KNEE_HYPEREXTENSION_DEG = 5.0
HIP_RANGE_DEG = (135.0, 305.0)
TORSO_LIMIT_DEG = 60.0


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """All modelling options of the biped, its controllers and the step map.

    Attributes
    ----------
    parameter_set : {"rabbit_tibia_distal", "rabbit", "hzd"}
        Link masses, lengths, inertias and COM offsets (SPEC.md section 1). The default,
        ``"rabbit_tibia_distal"``, is the published RABBIT set read with the tibia's COM offset
        measured from the foot (identified in docs/model_identification.md); ``"rabbit"`` is the
        literal published set.
    rotor_inertia : float
        Reflected rotor inertia added on each actuated relative joint q1..q4 [kg m^2]
        (0 = none; ``REFLECTED_ROTOR_INERTIA`` = 0.83 is the full RABBIT value).
    gravity : float
        [m/s^2].
    mu : float
        Static friction coefficient of the ground (stance foot and impact impulse).
    torque_limit : float
        Saturation of every joint torque [N m], link side.
    phase_rule : {"walking", "literal"}
        Reference switch of eq. 13. ``"walking"``: ref1 from the start of the step while the stance
        femur is in front of the vertical (theta1 > pi), ref2 after it passes the vertical.
        ``"literal"``: the paper's text read in SPEC.md's convention, ref1 while theta1 <= pi.
        The switch instant is located exactly (root-finding on theta1 = pi).
    saturation : {"clip", "none"}
        ``"clip"`` clips each torque of the feedback-linearising law to +-torque_limit.
    control_dt : float
        Sampling period of the digital controller [s]; torques are held (zero-order hold)
        between samples and recomputed at every sample, at the reference switch and at t = 0.
    sliding_law : {"implicit", "explicit"}
        Discretisation of eq. (11) at the control samples. ``"explicit"`` evaluates
        -k|sigma|^p sign(sigma) at the sample; with a hold this chatters numerically (the step map
        then jitters by ~1e-4 at 1 kHz). ``"implicit"`` evaluates it at the sliding variable
        predicted at the end of the hold (see :func:`metastable.control.sliding_law`); it tends to
        the same continuous-time law as control_dt -> 0, without chattering.
    substeps : int
        RK4 steps per control period (the integrator step is control_dt / substeps).
    max_step_time : float
        A swing phase lasting longer than this is a failure (``timeout``) [s].
    friction_check : {"dense", "off"}
        ``"dense"``: stance-foot friction (validity condition 1) checked at the start of every
        integrator step; ``"off"``: not enforced (for gait searches and studies only).
    impact_ground : {"struck", "next"}
        Ground whose normal is used for the impact checks: ``"struck"`` = the ground line the
        swing foot hit (through both feet), ``"next"`` = the slope of the coming step.
    params : dict or tuple of (name, value) pairs
        Per-parameter overrides of the named ``parameter_set`` (names of :data:`PARAMETER_NAMES`:
        ``m_*`` [kg], ``L_*`` [m], ``I_*`` about the link's own COM [kg m^2], ``c_*`` COM offset
        from the proximal joint [m]), e.g. ``{"c_tibia": 0.16}``. Stored sorted by name; validated
        (positive masses, lengths and inertias, every COM inside its link).
    knee_hyperextension_deg : float
        Posture validity (issue V): a knee (q3 or q4) more than this beyond straight, i.e.
        q > +limit, is a fall (``knee_hyperextension``). q = 0 is a straight knee and flexion is
        negative (SPEC.md section 2). 180 disables the check.
    hip_range_deg : (float, float)
        Mechanical range of the relative hip angles q1, q2 (femur relative to torso) [deg]; 180
        is the femur along the torso's downward line, larger is flexion (femur forward). Outside
        it is a fall (``hip_range``). (0, 360) disables the check.
    torso_limit_deg : float
        A torso further than this from upright, |q5| > limit, is a fall (``torso_fall``); at most
        90 (horizontal).
    hip_min_height_m : float
        A hip lower than this above the ground (along the normal of the ground under it) is a
        fall (``hip_low``); 0 disables the check (the hip touching the ground is always
        ``body_contact``).
    """

    parameter_set: str = DEFAULT_PARAMETER_SET
    rotor_inertia: float = 0.0
    gravity: float = 9.81
    mu: float = 0.6
    torque_limit: float = 50.0
    phase_rule: str = "walking"
    saturation: str = "clip"
    control_dt: float = 1e-3
    sliding_law: str = "implicit"
    substeps: int = 1
    max_step_time: float = 2.0
    impact_ground: str = "struck"
    friction_check: str = "dense"
    params: tuple = ()
    knee_hyperextension_deg: float = KNEE_HYPEREXTENSION_DEG
    hip_range_deg: tuple = HIP_RANGE_DEG
    torso_limit_deg: float = TORSO_LIMIT_DEG
    hip_min_height_m: float = 0.0

    def __post_init__(self):
        if self.parameter_set not in PARAMETER_SETS:
            raise ValueError(f"unknown parameter_set {self.parameter_set!r}; expected one of {sorted(PARAMETER_SETS)}")
        self._normalise_params()
        self._validate_posture()
        if self.phase_rule not in PHASE_RULES:
            raise ValueError(f"unknown phase_rule {self.phase_rule!r}; expected one of {PHASE_RULES}")
        if self.saturation not in SATURATIONS:
            raise ValueError(f"unknown saturation {self.saturation!r}; expected one of {SATURATIONS}")
        if self.impact_ground not in IMPACT_GROUNDS:
            raise ValueError(f"unknown impact_ground {self.impact_ground!r}; expected one of {IMPACT_GROUNDS}")
        if self.sliding_law not in SLIDING_LAWS:
            raise ValueError(f"unknown sliding_law {self.sliding_law!r}; expected one of {SLIDING_LAWS}")
        if self.friction_check not in FRICTION_CHECKS:
            raise ValueError(f"unknown friction_check {self.friction_check!r}; expected one of {FRICTION_CHECKS}")
        for name in ("rotor_inertia", "gravity", "mu", "torque_limit", "control_dt", "max_step_time"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val)):
                raise ValueError(f"{name} must be a finite number, got {val!r}")
        if self.rotor_inertia < 0 or self.mu <= 0 or self.torque_limit <= 0 or self.gravity <= 0:
            raise ValueError("rotor_inertia must be >= 0 and mu, torque_limit, gravity > 0")
        if not (1e-5 <= self.control_dt <= 1e-2):
            raise ValueError(f"control_dt must be in [1e-5, 1e-2] s, got {self.control_dt}")
        if not (isinstance(self.substeps, int) and 1 <= self.substeps <= 64):
            raise ValueError(f"substeps must be an integer in [1, 64], got {self.substeps!r}")
        if not (0.1 <= self.max_step_time <= 20):
            raise ValueError(f"max_step_time must be in [0.1, 20] s, got {self.max_step_time}")

    def _normalise_params(self):
        raw = self.params
        if isinstance(raw, dict):
            items = list(raw.items())
        else:
            try:
                items = [tuple(kv) for kv in raw]
            except TypeError:
                raise ValueError(f"params must be a mapping of parameter name to value, got {raw!r}") from None
        clean = {}
        for item in items:
            if len(item) != 2:
                raise ValueError(f"params must be (name, value) pairs, got {item!r}")
            name, val = item
            if name not in PARAMETER_NAMES:
                raise ValueError(f"unknown physical parameter {name!r} in params; known: {list(PARAMETER_NAMES)}")
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
                raise ValueError(f"params[{name!r}] must be a finite number, got {val!r}")
            if name in clean:
                raise ValueError(f"params names {name!r} twice")
            clean[name] = float(val)
        object.__setattr__(self, "params", tuple(sorted(clean.items())))
        p = self.link_parameters
        for name in PARAMETER_NAMES:
            kind = name.split("_", 1)[0]
            if p[name] <= 0:
                what = {"m": "mass", "L": "length", "I": "inertia", "c": "COM offset"}[kind]
                raise ValueError(f"{name} = {p[name]:g}: the {_PARAM_LINK[name]}'s {what} must be positive")
        for link in ("torso", "femur", "tibia"):
            c, L = p["c_" + link], p["L_" + link]
            if not c < L:
                raise ValueError(f"c_{link} = {c:g} m puts the {link}'s COM outside its link (length {L:g} m)")

    def _validate_posture(self):
        for name in ("knee_hyperextension_deg", "torso_limit_deg", "hip_min_height_m"):
            val = getattr(self, name)
            if isinstance(val, bool) or not (isinstance(val, (int, float)) and math.isfinite(val)):
                raise ValueError(f"{name} must be a finite number, got {val!r}")
        if not 0.0 <= self.knee_hyperextension_deg <= 180.0:
            raise ValueError(f"knee_hyperextension_deg must be in [0, 180], got {self.knee_hyperextension_deg}")
        if not 0.0 < self.torso_limit_deg <= 90.0:
            raise ValueError(f"torso_limit_deg must be in (0, 90] (at most horizontal), got {self.torso_limit_deg}")
        if not 0.0 <= self.hip_min_height_m < 2.0:
            raise ValueError(f"hip_min_height_m must be in [0, 2) m, got {self.hip_min_height_m}")
        try:
            lo, hi = (float(v) for v in self.hip_range_deg)
        except (TypeError, ValueError):
            raise ValueError(f"hip_range_deg must be two numbers (low, high) in degrees, got {self.hip_range_deg!r}") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo < 180.0 < hi <= 360.0):
            raise ValueError(f"hip_range_deg must satisfy 0 <= low < 180 < high <= 360, got ({lo:g}, {hi:g})")
        object.__setattr__(self, "hip_range_deg", (lo, hi))

    @property
    def link_parameters(self) -> dict:
        """Physical parameters in use: the named set with the ``params`` overrides applied."""
        p = dict(PARAMETER_SETS[self.parameter_set])
        p.update(dict(self.params))
        return p

    def to_dict(self) -> dict:
        """Every option as plain JSON types (the inverse of :meth:`from_dict`)."""
        d = dataclasses.asdict(self)
        d["params"] = dict(self.params)
        d["hip_range_deg"] = list(self.hip_range_deg)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        """A validated config from a dict of options; ValueError names an unknown or bad option."""
        if not isinstance(d, dict):
            raise ValueError(f"a model config must be a JSON object, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown model option(s) {sorted(unknown)}; known: {sorted(known)}")
        d = dict(d)
        if isinstance(d.get("hip_range_deg"), list):
            d["hip_range_deg"] = tuple(d["hip_range_deg"])
        return cls(**d)

    @classmethod
    def from_file(cls, path) -> "ModelConfig":
        """A validated config from a JSON file of options (see :meth:`from_dict`)."""
        p = Path(path)
        try:
            d = json.loads(p.read_text())
        except FileNotFoundError:
            raise ValueError(f"model config file {p} does not exist") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"model config file {p} is not valid JSON: {exc}") from None
        if not isinstance(d, dict):
            raise ValueError(f"model config file {p} must hold a JSON object")
        return cls.from_dict(d)

    def replace(self, **changes) -> "ModelConfig":
        """A copy with ``changes`` applied and validated (the config itself is frozen)."""
        return dataclasses.replace(self, **changes)

    def model_hash(self) -> str:
        """Short hash of everything that changes the step map (16 hex digits)."""
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


DEFAULT_CONFIG = ModelConfig()
