"""Ground truth of the virtual vehicle, recorded at every 10 ms tick.

TPTM truth relative to the configured nominal map f_n (DESIGN.md), derived
analytically from the plant's state, so it is exact (method.md 3, "what beta
means"). The plant's capacity is T_cap = g F(p_a - p_kiss) with the pack curve F
(``clutch.py``); the nominal map is required to have the same shape,
f_n(p) = s F(p - lambda_n) for one scale s (checked at construction, else the
true alpha and beta are undefined). With the actuator settled on the rising
branch, p_a = p_t - h/2 (play h) [- cpm_offset when driven by current], so

    T_cap = g F(p_t - h/2 - p_kiss) = (g/s) f_n(p_t - (p_kiss + h/2 - lambda_n))
    alpha = g / s                                   slope ratio
    beta  = p_kiss - lambda_n + h/2 [- cpm_offset]  shift of the whole chain
                                                     target -> actual -> torque
    beta_touch = p_kiss - lambda_n                  the touch point alone

``beta`` is what clutchd's TPTM adaptation should converge to (it differs from
``beta_touch`` by half the play width on the rising branch). g, p_kiss and h are
the plant's own state, so with a vehicle drawn per seed (``variation.py``) the
truth is the drawn vehicle's: its friction, touch point and play.

Other truth: the clutch torque T_ec (incl. drag), lock state, engagement index
(an engagement starts when the capacity rises above ``engage_threshold_nm``
after having been below ``release_threshold_nm``; a disengagement when it falls
below ``release_threshold_nm``), the true torque constant 1/c of the N paper.
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field

from clutchd.params import param, require, require_increasing, table
from clutchd.sim.tables import Table


@dataclass(frozen=True)
class NominalTptmParams:
    """The nominal TPTM f_n clutchd is configured with (DESIGN.md), for the truth only."""

    pressure_bar: tuple[float, ...] = table((0.0, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0), "bar")
    torque_nm: tuple[float, ...] = table((0.0, 0.0, 4.0, 10.0, 26.0, 44.0, 63.0, 102.0, 142.0, 182.0,
                                          262.0, 342.0), "Nm")

    def __post_init__(self) -> None:
        require_increasing("nominal.pressure_bar", self.pressure_bar)
        require_increasing("nominal.torque_nm", self.torque_nm, strict=False)
        require(len(self.pressure_bar) == len(self.torque_nm), "nominal: one torque per pressure")
        require(self.torque_nm[-1] > 0.0, "nominal: the map must carry torque somewhere")

    @property
    def intercept_bar(self) -> float:
        """lambda_n: the largest pressure with zero torque."""
        return max(p for p, t in zip(self.pressure_bar, self.torque_nm) if t <= 0.0)


@dataclass(frozen=True)
class TruthParams:
    nominal: NominalTptmParams = field(default_factory=NominalTptmParams)
    engage_threshold_nm: float = param(3.0, 0.0, 1000.0, "Nm", "capacity above it: engaged")
    release_threshold_nm: float = param(1.0, 0.0, 1000.0, "Nm", "capacity below it: released")

    def __post_init__(self) -> None:
        require(self.release_threshold_nm < self.engage_threshold_nm,
                "truth.release_threshold_nm must be below engage_threshold_nm")


TRUTH_FIELDS: tuple[str, ...] = (
    "t_s",
    "clutch_torque_nm",          # T_ec, true (locked: the torque that keeps both sides together)
    "clutch_capacity_nm",        # T_cap at the actual pressure
    "alpha",                     # true slope gain relative to f_n
    "beta_bar",                  # true chain shift relative to f_n (rising branch)
    "beta_touch_bar",            # touch point alone, p_kiss - lambda_n
    "play_bar",                  # actuator play width h
    "actuator_offset_bar",       # p_cmd - p_v now (+h/2 rising, -h/2 falling when settled)
    "torque_constant",           # 1/c
    "locked",                    # engine clutch locked (1/0)
    "engaged",                   # engine clutch engaged by the capacity thresholds (1/0)
    "engagement_index",          # engagements started so far
    "disengagement_index",       # disengagements so far
    "slip_rad_s",                # w_e - w_m
    "eng_speed_rad_s", "mot_speed_rad_s", "trans_in_speed_rad_s", "wheel_speed_rad_s",
    "eng_torque_nm",             # true engine net torque T_e
    "eng_torque_nom_nm",         # what the EMS reports (before quantization)
    "mot_torque_nm", "output_torque_nm",
    "target_pressure_bar",       # last CCU_1 target as received by the actuator ECU
    "command_pressure_bar",      # p_cmd: the target in effect (after dead time / timeout)
    "actual_pressure_bar", "piston_pos_mm",
    "pack_temp_degc", "oil_temp_degc",
    "gear", "shift_active", "vehicle_speed_kph",
    "clutch_torque_req_nm", "clutch_mode_req",
)


class TptmTruth:
    """alpha and beta of the plant's current state relative to f_n (module docstring)."""

    __slots__ = ("lambda_n_bar", "scale", "cpm_offset_bar")

    def __init__(self, nominal: NominalTptmParams, pack_dp_bar: tuple[float, ...],
                 pack_torque_nm: tuple[float, ...], cpm_offset_bar: float) -> None:
        f_n = Table(nominal.pressure_bar, nominal.torque_nm, "nominal TPTM")
        pack = Table(pack_dp_bar, pack_torque_nm, "clutch pack curve")
        lam = nominal.intercept_bar
        p_top = nominal.pressure_bar[-1]
        require(pack(p_top - lam) > 0.0, "truth: the pack curve carries no torque where f_n does")
        # s from the top of the map, then f_n(p) = s F(p - lambda_n) checked at every breakpoint
        s = f_n(p_top) / pack(p_top - lam)
        points = sorted(set(nominal.pressure_bar) | {d + lam for d in pack_dp_bar if d + lam <= p_top})
        worst = max(abs(s * pack(p - lam) - f_n(p)) for p in points if p >= lam)
        require(worst <= 1e-6 * f_n(p_top),
                f"truth: the pack curve is not the nominal TPTM's shape (off by {worst:.3g} Nm): "
                "true alpha/beta are undefined; make clutch.pack_torque_nm proportional to f_n")
        self.lambda_n_bar = lam
        self.scale = s
        self.cpm_offset_bar = cpm_offset_bar

    def alpha(self, friction_gain: float) -> float:
        return friction_gain / self.scale

    def beta_bar(self, kiss_bar: float, play_bar: float) -> float:
        return kiss_bar - self.lambda_n_bar + 0.5 * play_bar - self.cpm_offset_bar


class EngagementCounter:
    """Engagement/disengagement edges of the capacity, with hysteresis."""

    __slots__ = ("on_nm", "off_nm", "engaged", "engagements", "disengagements")

    def __init__(self, params: TruthParams) -> None:
        self.on_nm = params.engage_threshold_nm
        self.off_nm = params.release_threshold_nm
        self.engaged = False
        self.engagements = 0
        self.disengagements = 0

    def update(self, capacity_nm: float) -> None:
        if not self.engaged and capacity_nm > self.on_nm:
            self.engaged = True
            self.engagements += 1
        elif self.engaged and capacity_nm < self.off_nm:
            self.engaged = False
            self.disengagements += 1


class TruthLog:
    """Rows of ``TRUTH_FIELDS`` in one flat ``array('d')`` (one C call per row).

    ``log["alpha"]`` is that column as an ``array('d')``; ``log.columns()`` all of
    them; ``numpy.frombuffer(log.data).reshape(-1, len(TRUTH_FIELDS))`` the table.
    """

    __slots__ = ("data", "_index")

    def __init__(self) -> None:
        self.data = array("d")
        self._index = {name: i for i, name in enumerate(TRUTH_FIELDS)}

    def append(self, row: tuple[float, ...]) -> None:
        """One row, values in ``TRUTH_FIELDS`` order."""
        self.data.extend(row)

    def __len__(self) -> int:
        return len(self.data) // len(TRUTH_FIELDS)

    def __getitem__(self, name: str) -> array:
        return self.data[self._index[name]::len(TRUTH_FIELDS)]

    def columns(self) -> dict[str, array]:
        return {name: self[name] for name in TRUTH_FIELDS}

    def last(self) -> dict[str, float]:
        """The latest row as a dict (empty log: KeyError)."""
        if not len(self):
            raise KeyError("truth log is empty")
        return dict(zip(TRUTH_FIELDS, self.data[-len(TRUTH_FIELDS):]))
