"""Request and response models of the REST API (separate classes; the OpenAPI document is built
from them). Units are in the field names: model metres (`_m`), instrument millimetres (`_mm`),
residuals micrometres (`_um`), seconds (`_s`, Unix time for `t_s`/`since_s`/`until_s`).

Mode requests reuse service.orientation_schema's `ModeSpec` variants (plus `DisabledSpec`), the
orientation document is its `OrientationModel`.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, Union, get_args

from pydantic import BaseModel, ConfigDict, Field

from api.geo_schemas import CrsInfo
from service.columns import RecordingMode
from service.orientation_schema import FiducialModel, ModeSpec, OrientationModel

_IN = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


def _ex(*examples: dict[str, Any]) -> ConfigDict:
    """Response model config with examples."""
    return ConfigDict(json_schema_extra={"examples": list(examples)})


def _ex_in(*examples: dict[str, Any]) -> ConfigDict:
    """Request model config (extra keys rejected, no NaN) with examples."""
    return ConfigDict(extra="forbid", allow_inf_nan=False, strict=True,
                      json_schema_extra={"examples": list(examples)})


# =============================================================================== errors
class FieldProblem(BaseModel):
    """One invalid input field."""

    model_config = _ex({"field": "body.contour.z_c_m", "message": "Input should be a valid number"})
    field: str = Field(description="Dotted path of the field (body./query./path. prefix)")
    message: str


class ErrorAnswer(BaseModel):
    """Every error answer: a sentence naming the problem; `errors` lists bad fields (422)."""

    model_config = _ex(
        {"detail": "body.contour.z_c_m: Input should be a valid number",
         "errors": [{"field": "body.contour.z_c_m", "message": "Input should be a valid number"}]},
        {"detail": "faulted (left_stage: link lost); reset first", "errors": []})
    detail: str
    errors: list[FieldProblem] = Field(default_factory=list)


# =============================================================================== status
class HealthAnswer(BaseModel):
    """Liveness of the daemon and its control loop."""

    model_config = _ex({"status": "ok", "loop_running": True, "state": "running", "seq": 10421,
                        "stream_clients": 1})
    status: Literal["ok"]
    loop_running: bool = Field(description="The control loop thread runs")
    state: str
    seq: int = Field(description="Sequence number of the latest snapshot")
    stream_clients: int = Field(description="Connected WS /stream clients")
    stream_skipped_slow: int = Field(0, description="WS /stream snapshots not sent to a client "
                                     "whose connection had not drained (skip-to-latest)")
    stream_dropped_slow: int = Field(0, description="WS /stream clients closed (1013) for not "
                                     "reading")


class ModelPointOut(BaseModel):
    """Model point (metres); `valid` False where none is defined (comparator, no orientation)."""

    x_m: float
    y_m: float
    z_m: float
    valid: bool


class StageCoordsOut(BaseModel):
    """The four instrument coordinates, mm in each stage's frame."""

    xl_mm: float
    yl_mm: float
    xr_mm: float
    yr_mm: float


class DeviceHealthOut(BaseModel):
    """One device as the loop sees it."""

    name: str = Field(description="encoders, left_stage or right_stage")
    bus: str
    ok: bool = Field(description="The last transaction succeeded")
    consecutive_errors: int
    transactions: int
    errors: int
    last_error: str
    latency_ms: float = Field(description="Round trip of the last transaction, ms")
    status_x: int = Field(description="Stage status word x (bits per the ds-stage profile)")
    status_y: int
    alarm_code: int
    bus_transactions: int = Field(description="Modbus transactions by the driver (setpoint "
                                  "cycles, control words, reads); refreshed every 50 cycles")
    errors_by_kind: dict[str, int] = Field(description="Failed attempts by kind: timeout, "
                                           "exception, frame, disconnected, port_gone, ...")
    retries: int = Field(description="Extra attempts within the cycle budget")
    reconnects: int = Field(description="Successful (re)connections of the device's bus")
    last_latency_ms: float | None = Field(description="Last successful Modbus transaction, ms")
    p50_latency_ms: float | None = Field(description="Median over the last 1024, ms")
    p99_latency_ms: float | None = Field(description="99th percentile over the last 1024, ms")
    wire_ms_per_cycle: float | None = Field(description="RTU: theoretical line time of the "
                                            "device's frames per cycle, ms (null on TCP)")
    missed: int = Field(description="Exchanges the device was asked for and did not answer "
                        "(ridden through until it is silent for comm_loss_trip_ms)")
    missed_by_kind: dict[str, int] = Field(description="`missed` by kind: timeout, frame, ...")
    not_asked: int = Field(description="Exchanges skipped: another device on the same bus used "
                           "the cycle's time (not counted against this device)")
    longest_silence_ms: float = Field(description="Longest time without an answer since "
                                      "start, ms (the current silence included)")


class LoopStatsOut(BaseModel):
    """Cycle timing over the last ~1000 cycles (ms) and loop counters."""

    cycles: int
    nominal_period_ms: float
    rate_hz: float = Field(description="Measured mean cycle rate, Hz")
    period_p50_ms: float
    period_p99_ms: float
    period_max_ms: float
    busy_p99_ms: float
    overruns: int = Field(description="Cycles past their deadline since start (counted, not "
                          "a fault)")
    consecutive_overruns: int
    solver_errors: int
    limit_clips: int
    longest_period_ms: float = Field(description="Longest cycle period since start, ms")
    max_period_ms: float = Field(description="A longer period latches a fault, ms")
    comm_loss_trip_ms: float = Field(description="A device silent this long latches a "
                                     "fault, ms")
    broadcast_latch: bool = Field(default=False, description="The broadcast latch is in use "
                                  "(loop.broadcast_latch as resolved; \"auto\": every stage on "
                                  "one RTU bus with the latch fields)")
    latches: int = Field(default=0, description="Broadcast latches sent since start")
    latch_errors: int = Field(default=0, description="Broadcast latches that failed since "
                              "start (counted, not a fault: the stages keep their last "
                              "setpoints, their comm watchdog stops them if it lasts)")
    latches_held: int = Field(default=0, description="Broadcast latches held back since start "
                              "because they would have come too late for a limited move's "
                              "setpoints (the stages kept following the last latched ones; "
                              "never two in a row)")
    feed_forward: bool = Field(default=False, description="Any stage gets the velocity "
                               "feed-forward (devices.*.feed_forward as resolved)")


class RecordingOut(BaseModel):
    """Point recording: single, time (every interval_s) or distance (every distance_m)."""

    mode: str
    active: bool
    interval_s: float
    distance_m: float
    label: str
    code: str = ""
    points_committed: int
    last_point_id: int | None


_STATUS_EXAMPLE: dict[str, Any] = {
    "seq": 10421, "t_mono_s": 8812.31, "t_wall_s": 1797170000.25, "state": "running",
    "mode": "contour", "mode_params": {"z_c_m": 120.0, "pairing": "left"},
    "known": {"xl_mm": 112.4, "yl_mm": 121.9},
    "model": {"x_m": 460.2, "y_m": 11.8, "z_m": 120.0, "valid": True},
    "target": {"xl_mm": 112.4, "yl_mm": 121.9, "xr_mm": 20.1, "yr_mm": 122.3},
    "commanded": {"xl_mm": 112.4, "yl_mm": 121.9, "xr_mm": 20.1, "yr_mm": 122.3},
    "actual": {"xl_mm": 112.4, "yl_mm": 121.9, "xr_mm": 20.1, "yr_mm": 122.3},
    "yparallax_um": 0.0, "known_set": "", "fault": "", "fault_t_wall_s": None, "fault_seq": 0,
    "fault_restored": False, "fault_safe": False, "solver_error": "",
    "sensitivity": {"xl_mm": [0.0098, -0.0001, 0.0003], "yl_mm": [0.0001, 0.0099, -0.0021]},
    "ground_m_per_um": 0.0101,
    "foot_switch": False, "orientation_id": 3,
    "devices": [{"name": "encoders", "bus": "encoders", "ok": True, "consecutive_errors": 0,
                 "transactions": 10421, "errors": 0, "last_error": "", "latency_ms": 0.31,
                 "status_x": 0, "status_y": 0, "alarm_code": 0, "bus_transactions": 10425,
                 "errors_by_kind": {}, "retries": 0, "reconnects": 1,
                 "last_latency_ms": 0.29, "p50_latency_ms": 0.3, "p99_latency_ms": 0.62,
                 "wire_ms_per_cycle": None, "missed": 0, "missed_by_kind": {},
                 "not_asked": 0, "longest_silence_ms": 4.1}],
    "loop": {"cycles": 10421, "nominal_period_ms": 4.0, "rate_hz": 250.0, "period_p50_ms": 4.0,
             "period_p99_ms": 4.3, "period_max_ms": 5.1, "busy_p99_ms": 1.2, "overruns": 0,
             "consecutive_overruns": 0, "solver_errors": 0, "limit_clips": 0,
             "longest_period_ms": 9.8, "max_period_ms": 150.0, "comm_loss_trip_ms": 100.0,
             "broadcast_latch": False, "latches": 0, "latch_errors": 0, "latches_held": 0,
             "feed_forward": False},
    "recording": {"mode": "single", "active": False, "interval_s": 1.0, "distance_m": 1.0,
                  "label": "", "code": "", "points_committed": 12, "last_point_id": 12},
    "enabled": True}


class StatusAnswer(BaseModel):
    """The latest control-loop snapshot."""

    model_config = _ex(_STATUS_EXAMPLE)
    seq: int = Field(description="Snapshot sequence number (one per cycle)")
    t_mono_s: float = Field(description="Monotonic time of the cycle, s")
    t_wall_s: float = Field(description="Unix time of the cycle, s")
    state: Literal["starting", "disabled", "running", "fault", "stopped"]
    mode: str = Field(description="disabled, ap, point, contour, profile, parallax, comparator")
    mode_params: dict[str, Any] = Field(description="Parameters of the active mode")
    known: dict[str, float] = Field(description="The mode's known coordinates by name")
    model: ModelPointOut
    target: StageCoordsOut = Field(description="Stage coordinates solved by the mode")
    commanded: StageCoordsOut = Field(description="Setpoints after safety, as written")
    actual: StageCoordsOut = Field(description="Positions read back from the stages")
    yparallax_um: float
    known_set: str = Field(description="Profile: left or handover")
    fault: str = Field(description="Latched fault reason, empty when none")
    fault_t_wall_s: float | None = Field(description="Unix time the fault latched, s")
    fault_seq: int = Field(description="Snapshot seq that first showed the fault (of the "
                           "process that latched it), 0 when none")
    fault_restored: bool = Field(description="The fault latched before this daemon started "
                                 "(restored from the state directory; still needs POST /reset)")
    fault_safe: bool = Field(description="Faulted and safe: recorded durably, STOP reached "
                             "every stage (or a silent stage's comm watchdog ran out)")
    solver_error: str = Field(description="Why the last step was refused, empty when none")
    sensitivity: dict[str, list[float]] = Field(
        description="Precision of the current solution: per known stage coordinate, the ground "
        "displacement [dX, dY, dZ] in m per 1 um of stage error (first order)")
    ground_m_per_um: float | None = Field(
        description="The largest ground displacement (m) per 1 um of error in one known stage "
        "coordinate; null without a solution (or a singular one)")
    foot_switch: bool
    orientation_id: int | None
    devices: list[DeviceHealthOut]
    loop: LoopStatsOut
    recording: RecordingOut
    enabled: bool = Field(description="The stages' enable bit is commanded")


# =============================================================================== control
class DisabledSpec(BaseModel):
    """Mode "disabled": the stages come to rest and follow nothing."""

    model_config = _IN
    mode: Literal["disabled"]


_SPECS = get_args(get_args(ModeSpec)[0])
#: PUT /mode body: a discriminated union on `mode`.
ModeRequest = Annotated[Union[DisabledSpec, *_SPECS],  # type: ignore[valid-type]
                        Field(discriminator="mode")]

MODE_EXAMPLES: dict[str, dict[str, Any]] = {
    "contour": {"summary": "Contour at Z = 120.0 m, left pairing",
                "value": {"mode": "contour", "z_c_m": 120.0, "pairing": "left"}},
    "profile": {"summary": "Profile at azimuth 30 deg through offset 15 m, midpoint handover",
                "value": {"mode": "profile", "azimuth": {"value": 30.0, "unit": "deg"},
                          "offset_m": 15.0, "rule": "midpoint"}},
    "profile_through": {"summary": "Profile through two ground points",
                        "value": {"mode": "profile",
                                  "through": [{"x_m": 100.0, "y_m": 0.0},
                                              {"x_m": 800.0, "y_m": 40.0}],
                                  "rule": "auto"}},
    "point": {"summary": "Point measurement (foot disk gives Z)", "value": {"mode": "point"}},
    "ap": {"summary": "AP mode (hand-wheels give X, Y)", "value": {"mode": "ap"}},
    "parallax": {"summary": "Parallax (original DS)", "value": {"mode": "parallax"}},
    "comparator": {"summary": "Comparator on the left photo",
                   "value": {"mode": "comparator", "photo": "left", "hold_x_mm": 115.0,
                             "hold_y_mm": 125.0}},
    "disabled": {"summary": "Disable (stages come to rest)", "value": {"mode": "disabled"}},
}


class CommandAnswer(BaseModel):
    """The control loop's answer to a command (it took effect before snapshot `seq`)."""

    model_config = _ex({"message": "mode contour", "seq": 10422,
                        "data": {"known": {"xl_mm": 112.4, "yl_mm": 121.9}}})
    message: str
    seq: int = Field(description="First snapshot sequence number with the command applied")
    data: dict[str, Any] = Field(default_factory=dict, description="Command-specific data")


class RecordingRequest(BaseModel):
    """Recording mode: single (one point per foot press / POST /points), time (every
    interval_s seconds) or distance (every distance_m model metres of travel); `active` starts
    or stops a time/distance run."""

    model_config = _ex_in({"mode": "time", "interval_s": 0.5, "label": "road", "active": True},
                          {"mode": "distance", "distance_m": 2.0, "label": "c120",
                           "active": True},
                          {"mode": "single"})
    mode: RecordingMode = "single"
    interval_s: float = Field(default=1.0, gt=0, le=86400.0, description="Seconds between points")
    distance_m: float = Field(default=1.0, gt=0, le=1e6,
                              description="Model metres of travel between points")
    label: str = Field(default="", max_length=200)
    active: bool = False
    code: str = Field(default="", max_length=200,
                      description="Feature code of the points recorded (run and foot switch)")


# =============================================================================== orientation
class OrientationAnswer(BaseModel):
    """The active orientation: its version id and document (null before one is loaded)."""

    model_config = _ex({"orientation_id": 3, "orientation": None})
    orientation_id: int | None
    orientation: OrientationModel | None


class OrientationLoaded(BaseModel):
    """Data of a PUT /orientation answer."""

    orientation_id: int = Field(description="Version id stored with every point from now on")


class OrientationLoadedAnswer(CommandAnswer):
    """PUT /orientation answer."""

    model_config = _ex({"message": "orientation 4 active", "seq": 20011,
                        "data": {"orientation_id": 4}})
    data: OrientationLoaded  # type: ignore[assignment]


class MeasuredFiducial(BaseModel):
    """A fiducial mark as measured on the stage (instrument frame, mm)."""

    model_config = _IN
    name: str = Field(min_length=1, max_length=40)
    x_mm: float = Field(ge=-1e4, le=1e4)
    y_mm: float = Field(ge=-1e4, le=1e4)


class InteriorFitRequest(BaseModel):
    """Measured fiducials of one photo; calibrated ones are paired by name, taken from
    `calibrated` or else from the active orientation's camera of that photo."""

    model_config = _ex_in({
        "model": "affine",
        "measured": [{"name": "1", "x_mm": 11.95, "y_mm": 10.12},
                     {"name": "2", "x_mm": 238.1, "y_mm": 10.6},
                     {"name": "3", "x_mm": 237.7, "y_mm": 236.9},
                     {"name": "4", "x_mm": 11.5, "y_mm": 236.4}],
        "calibrated": [{"name": "1", "x_mm": -113.0, "y_mm": -113.0},
                       {"name": "2", "x_mm": 113.0, "y_mm": -113.0},
                       {"name": "3", "x_mm": 113.0, "y_mm": 113.0},
                       {"name": "4", "x_mm": -113.0, "y_mm": 113.0}],
        "max_residual_um": 10.0})
    model: Literal["affine", "similarity", "projective"] = "affine"
    measured: list[MeasuredFiducial] = Field(min_length=1, max_length=64)
    calibrated: list[FiducialModel] | None = Field(
        default=None, max_length=64,
        description="Calibrated photo coordinates (mm); default: the active camera's fiducials")
    max_residual_um: float = Field(default=15.0, gt=0, le=1e5,
                                   description="Residual above which a fiducial is flagged, um")


class FiducialResidual(BaseModel):
    """Residual of one fiducial (measured minus fitted, instrument frame, um)."""

    name: str
    vx_um: float
    vy_um: float
    flagged: bool = Field(description="Residual length above max_residual_um")


class InteriorAffineOut(BaseModel):
    """The fitted interior orientation as the affine photo -> instrument map (seed eq 2)."""

    e11: float
    e12: float
    e21: float
    e22: float
    dx_mm: float
    dy_mm: float


class InteriorFitAnswer(BaseModel):
    """The fitted parameters, residuals and precision. Nothing is stored or applied: PUT the
    orientation with `interior` to use it."""

    model_config = _ex({
        "photo": "left", "model": "affine",
        "params": {"e11": 1.0002, "e12": -0.0031, "e21": 0.0035, "e22": 0.9995,
                   "dx_mm": 125.0, "dy_mm": 123.5},
        "residuals": [{"name": "1", "vx_um": 1.2, "vy_um": -0.8, "flagged": False}],
        "rms_um": 1.4, "sigma0_um": 2.0, "redundancy": 2, "max_residual_um": 2.1,
        "interior": {"e11": 1.0002, "e12": -0.0031, "e21": 0.0035, "e22": 0.9995,
                     "dx_mm": 125.0, "dy_mm": 123.5}})
    photo: Literal["left", "right"]
    model: Literal["affine", "similarity", "projective"]
    params: dict[str, float] = Field(description="Fitted parameters by name")
    residuals: list[FiducialResidual]
    rms_um: float
    sigma0_um: float
    redundancy: int
    max_residual_um: float = Field(description="Largest residual length, um")
    interior: InteriorAffineOut | None = Field(
        description="As an affine interior orientation (affine/similarity fits), else null")


# =============================================================================== points
class PointRequest(BaseModel):
    """Record the current point with a label and/or a feature code."""

    model_config = _ex_in({"label": "spot height", "code": "SH"}, {"label": "c120"})
    label: str = Field(default="", max_length=200)
    code: str = Field(default="", max_length=200, description="Feature code")


class PointOut(BaseModel):
    """A stored point: model X, Y, Z (m), the four instrument coordinates (mm), the mode, the
    orientation version, label/code, what triggered it and when (Unix s)."""

    model_config = _ex({"id": 12, "t_s": 1797170000.25, "mode": "contour", "x_m": 460.2,
                        "y_m": 11.8, "z_m": 120.0, "xl_mm": 112.4, "yl_mm": 121.9,
                        "xr_mm": 20.1, "yr_mm": 122.3, "orientation_id": 3, "label": "c120",
                        "code": "", "trigger": "rest", "seq": 10422,
                        "ground_m_per_um": 0.0101,
                        "sensitivity": {"xl_mm": [0.0098, -0.0001, 0.0003],
                                        "yl_mm": [0.0001, 0.0099, -0.0021]}})
    id: int
    t_s: float
    mode: str
    x_m: float
    y_m: float
    z_m: float
    xl_mm: float
    yl_mm: float
    xr_mm: float
    yr_mm: float
    orientation_id: int | None
    label: str
    code: str
    trigger: str = Field(description="rest, foot, time or distance")
    seq: int = Field(description="Snapshot sequence number the point was taken at")
    ground_m_per_um: float | None = Field(
        default=None, description="Precision of the solution: the largest ground displacement "
        "(m) per 1 um of error in one known stage coordinate; null when unknown")
    sensitivity: dict[str, list[float]] | None = Field(
        default=None, description="Precision of the solution the point was recorded from, as "
        "/status gives it: per known stage coordinate of its mode (xl_mm, yl_mm, xr_mm, yr_mm), "
        "the ground displacement [dX, dY, dZ] in m per 1 um of stage error (first order); {} "
        "for a mode without known stage coordinates (ap, comparator); null when unknown (a "
        "point stored before this field)")


class PointRecorded(BaseModel):
    """Data of a POST /points answer (sent only after the SQLite commit)."""

    point_id: int
    point: PointOut
    crs: CrsInfo | None = Field(default=None, description="The CRS of the point's x_m, y_m, z_m")


class PointRecordedAnswer(CommandAnswer):
    """POST /points answer."""

    model_config = _ex({"message": "point 12 recorded", "seq": 10422,
                        "data": {"point_id": 12, "point": PointOut.model_config[
                            "json_schema_extra"]["examples"][0]}})  # type: ignore[index]
    data: PointRecorded  # type: ignore[assignment]


class PointDeletedAnswer(BaseModel):
    """DELETE /points/{id} answer (sent after the deletion is committed): the deleted point."""

    model_config = _ex({"message": "point 12 deleted", "data": {
        "point_id": 12, "point": PointOut.model_config[
            "json_schema_extra"]["examples"][0]}})  # type: ignore[index]
    message: str
    data: PointRecorded


class PointPage(BaseModel):
    """One page of points by ascending id; pass `next_cursor` as `cursor` for the next page
    (null: this was the last page)."""

    model_config = _ex({"points": [], "count": 0, "next_cursor": None, "total": 0,
                        "crs": CrsInfo.model_config["json_schema_extra"][  # type: ignore[index]
                            "examples"][1]})
    points: list[PointOut]
    count: int = Field(description="Points on this page")
    next_cursor: int | None
    total: int = Field(description="Points in the store (all filters ignored)")
    crs: CrsInfo | None = Field(description="The CRS of x_m, y_m, z_m on this page (null: "
                                            "the page mixes CRSs, see crs_by_orientation)")
    crs_by_orientation: dict[str, str] = Field(
        default_factory=dict, description="Orientation id on this page -> its CRS "
                                          "('EPSG:<code>', 'local' or WKT)")
