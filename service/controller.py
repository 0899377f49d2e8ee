"""The control loop: it owns the instrument state; the API reads snapshots and submits commands.

Threading (measured in bench/service_threading.py, docs/service.md): the loop runs on its own
thread with its own asyncio event loop; uvicorn and the API run on the main thread's loop. The two
share nothing mutable: the loop publishes a new immutable `Snapshot` each cycle (one reference
assignment, atomic under the GIL) and takes commands from a `queue.SimpleQueue`, applying them at
the update of the next cycle (so a mode change is atomic). Answers go back to the submitter's
event loop with `call_soon_threadsafe`; the loop never waits for the API.

One cycle (`Controller._cycle`; period 1/rate_hz on TCP, deadline-scheduled; free-running up to
the RTU ceiling) is read -> update -> write (service.cycle):
1. read: the encoders at the cycle's deadline; the stage exchanges issued by the previous cycle
   (in flight meanwhile; on a bus shared with the encoders collected first), with their actual
   positions and status; the queued commands and the store's acknowledgements -> `Readings`;
2. update (`service.cycle.update.Update.step`, pure): supervision (comm health, the latched
   fault's safety, stage alarms, following error, periods), the commands, encoder increments x
   gear ratios -> the mode's solver step -> safety (soft limits, vmax, amax, never NaN), the
   recording triggers -> this cycle's setpoints, control word and events;
3. write: both stage exchanges (FC23, else FC16 + FC03) issued concurrently, not awaited (on
   separate buses they overlap the next cycle's encoder read, so an encoder change reaches the
   stages within one cycle + wire time); the events (store writes); the snapshot; the answers.

Faults stop the stages: the control word's STOP bit is set and the setpoints freeze at the actual
positions, from the exchanges issued by the cycle that detects it. A fault is latched until
`Reset`, also across a restart: it is recorded in the store when it latches (reason, Unix time,
seq), and a controller whose store holds one comes up in that fault (stages stopped, not
enabled) once the devices answer. `fault_safe` says the latched fault is safe: recorded, and
STOP reached every stage or a silent stage's own comm watchdog has run out (the daemon's systemd
pings go on then).
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import logging
import queue
import statistics
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from drivers.errors import DriverError
from drivers.eventloop import new_event_loop
from service.commands import ApplyOrientation, CommandRejected, CommandResult
from service.config import DaemonConfig
from service.cycle.devstats import DeviceStats
from service.cycle.events import (
    AlarmCleared,
    ClearFault,
    Event,
    MarkApplied,
    Pending,
    Reply,
    SaveFault,
    SavePoint,
)
from service.cycle.state import Quad, Readings
from service.cycle.update import MAX_COMMANDS_PER_CYCLE, Update
from service.devices import (
    CONTROL_ENABLE,
    CONTROL_STOP,
    EncoderSample,
    Instrument,
    StageSample,
)
from service.features import SaveFeature
from service.motion import TYPICAL_ALPHA
from service.precision import snapshot_precision
from service.snapshot import LoopStats, ModelPoint, RecordingState, Snapshot, StageCoords
from service.store import PointStore
from solver.errors import SolverError
from solver.photo import Stereo

log = logging.getLogger("dsplotter.loop")


@dataclass(slots=True)
class _Inflight:
    """The stage exchanges issued in one cycle: one task per stage, and what they write."""

    left: asyncio.Task[tuple[Any, str | None, float, str]]
    right: asyncio.Task[tuple[Any, str | None, float, str]]
    control: int
    setpoints: Quad
    issued_s: float  # monotonic
    velocities: Quad = (0.0, 0.0, 0.0, 0.0)  # the feed-forward written with them (mm/s)


def next_cycle_start(next_t: float, start: float, end: float, period_s: float,
                     free_running: bool, max_free_s: float) -> tuple[float, bool]:
    """(when the next cycle starts, whether this one overran), monotonic seconds.

    Fixed rate (all buses TCP): cycles start on a grid of absolute deadlines `period_s` apart;
    `next_t` is this cycle's start slot. A cycle that ends after the next slot overran, and the
    grid restarts at its end: the loop resynchronises rather than bursting catch-up cycles (a
    late cycle's lateness is lost; each overrun stays one event).
    Free-running (any RTU bus): the next cycle may start `period_s` (the ceiling's period)
    after this one started; an overrun is a cycle longer than `max_free_s`."""
    if free_running:
        return start + period_s, (end - start) > max_free_s
    slot = next_t + period_s
    if end <= slot:
        return slot, False
    return end, True




def cycle_dt(elapsed_s: float, typical_s: float, period_s: float, free_running: bool,
             max_free_s: float) -> tuple[float, float]:
    """(the cycle's dt for the update, the new typical period), seconds.

    Fixed rate (all TCP): dt = the elapsed time, capped at the period. Free-running (any RTU
    bus): capped at the typical period instead, the smoothed elapsed time (at least
    `period_s`, the ceiling's, at most `max_free_s`): a bus-bound loop at 30 Hz gets the
    limiter's vmax / amax in real time (capped at the ceiling's 10 ms, its moves and its
    tracking ran at a third of them: ~1 mm of lag at 10 mm/s), while one stalled cycle still
    gets no larger step than a typical one."""
    if not free_running:
        return min(elapsed_s, period_s), typical_s
    typical_s += TYPICAL_ALPHA * (min(max(elapsed_s, period_s), max_free_s) - typical_s)
    return min(elapsed_s, typical_s), typical_s


class Controller:
    """Owns the control loop thread. Public, thread-safe API (used by api/ and service.daemon):

    - `snapshot()` -> the latest `Snapshot` (never blocks);
    - `await submit(cmd)` -> `CommandResult`, or raises `CommandRejected(reason, http_status)`;
    - `points` -> the `PointStore` (read-only queries for the API);
    - `stereo`, `orientation_id` -> the active orientation (None before one is loaded);
    - `start()`, `wait_ready(timeout_s)`, `request_stop()`, `join(timeout_s)`, `healthy()`.
    """

    def __init__(self, config: DaemonConfig, instrument: Instrument, store: PointStore, *,
                 stereo: Stereo | None = None, orientation_id: int | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 wall_clock: Callable[[], float] = time.time) -> None:
        self.config = config
        self.points = store
        self._inst = instrument
        self._clock = clock
        self._wall = wall_clock
        self._queue: queue.SimpleQueue[Pending] = queue.SimpleQueue()
        self._stop_requested = threading.Event()
        self._ready = threading.Event()
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self.exit_error = ""
        self.period_s = config.period_s
        offsets = config.deadline_offsets_s()
        #: each device's exchange deadline after the cycle start (s): the cycle budget
        self.deadline_offsets_s = (offsets["encoders"], offsets["left_stage"],
                                   offsets["right_stage"])
        enc_bus = instrument.encoders.bus
        #: a stage sharing the encoders' bus waits for the encoder slot: the stage exchanges
        #: are issued once the encoder reading is in, and their deadlines count from then
        self._stage_shares_enc_bus = enc_bus in (instrument.left.bus, instrument.right.bus)
        #: a stage takes a velocity feed-forward (devices.*.feed_forward): the exchanges carry
        #: the planner's velocities
        self._feed_forward = config.any_feed_forward
        #: the broadcast latch (loop.broadcast_latch): once both stage exchanges are done,
        #: one RTU broadcast makes both stages take their (pending) setpoints at once
        self._latch = (getattr(instrument, "latch", None)
                       if config.latch_on else None)
        #: the stage exchanges' deadlines after their issue (s): the stage slots that come
        #: after the encoder slot on a shared bus, the whole budget on a bus of their own
        self.stage_deadline_offsets_s = tuple(
            offsets[key] - (offsets["encoders"] if bus == enc_bus else 0.0)
            for key, bus in (("left_stage", instrument.left.bus),
                             ("right_stage", instrument.right.bus)))
        #: the stage exchanges issued by the previous cycle (still in flight, normally done
        #: when the next cycle looks), with the control word and setpoints they carry
        self._inflight: _Inflight | None = None
        #: under the latch, the setpoints in effect in the stages (the last exchange whose
        #: latch was sent): (setpoints, feed-forward, when latched, monotonic s), None unknown
        self._in_effect: tuple[Quad, Quad, float] | None = None
        self._latched_s = 0.0  # when the last broadcast latch was sent (monotonic s)
        self.latches = 0  # broadcast latches sent (loop.broadcast_latch)
        self.latch_errors = 0  # broadcast latches that failed
        self.latches_held = 0  # broadcast latches held back: too late (Output.latch_by_s)
        self._latch_held_issue_s = -1.0  # the issue instant of the exchanges last held back
        self._free_running = config.any_rtu
        # ---- loop-thread state (touched only by the loop thread once started) ----
        #: the update: the instrument state and everything a cycle decides (service.cycle)
        self._u = Update(config, (instrument.encoders.bus, instrument.left.bus,
                                  instrument.right.bus),
                         stereo=stereo, orientation_id=orientation_id,
                         restored_fault=store.latched_fault())
        self._readings = Readings()
        self._fault_saved_token = -1  # set by the store's writer thread after the commit
        self._period_trip_armed = False  # set by arm_period_trip (any thread)

        def rtu(bus: str) -> bool:
            b = config.buses.get(bus)
            return b is not None and b.kind == "rtu"

        self._devs = {
            "encoders": DeviceStats("encoders", instrument.encoders.bus,
                                    rtu=rtu(instrument.encoders.bus)),
            "left_stage": DeviceStats("left_stage", instrument.left.bus,
                                      rtu=rtu(instrument.left.bus)),
            "right_stage": DeviceStats("right_stage", instrument.right.bus,
                                       rtu=rtu(instrument.right.bus)),
        }
        self._dev_enc = self._devs["encoders"]
        self._dev_left = self._devs["left_stage"]
        self._dev_right = self._devs["right_stage"]
        # _publish: the immutable parts of the last snapshot, reused while their source is the
        # same object (a new tuple / solution / mode is a new object)
        self._pub_sol: Any = self
        self._pub_model = ModelPoint()
        self._pub_precision: tuple[tuple[tuple[str, float, float, float], ...], float | None] = (
            (), None)
        self._pub_known_src: tuple[Any, Any] = (self, self)
        self._pub_known: tuple[tuple[str, float], ...] = ()
        self._pub_coords: list[tuple[Any, StageCoords]] = [(None, StageCoords())] * 3
        self._pub_rec_key: tuple[Any, ...] = ()
        self._pub_rec = RecordingState()
        self._refresh_next = 0  # the device whose driver counters _update_stats copies next
        self._cycles = 0
        self._periods: deque[float] = deque(maxlen=1000)
        self._busy: deque[float] = deque(maxlen=1000)
        self._stats = LoopStats(nominal_period_ms=self.period_s * 1000,
                                max_period_ms=config.max_period_s * 1000.0,
                                comm_loss_trip_ms=config.comm_loss_trip_s * 1000.0,
                                broadcast_latch=self._latch is not None,
                                feed_forward=self._feed_forward)
        self._acks: queue.SimpleQueue[tuple[Any, int | None, BaseException | None]] = \
            queue.SimpleQueue()
        self._snapshot = Snapshot(seq=0, t_mono_s=clock(), t_wall_s=wall_clock(),
                                  state="starting", mode=self._u.st.mode_name)

    # white-box views of the update's state (tests, bench/cycle_cost.py)
    @property
    def _state(self) -> str:
        return self._u.st.state

    @property
    def _mode(self) -> Any:
        return self._u.st.mode

    @_mode.setter
    def _mode(self, mode: Any) -> None:
        self._u.st.mode = mode

    # ================================================================== public, thread-safe
    def snapshot(self) -> Snapshot:
        """The latest published snapshot (immutable; never blocks)."""
        return self._snapshot

    def period_samples_s(self) -> tuple[float, ...]:
        """The last ~1000 measured cycle periods (s), oldest first (benchmarks)."""
        for _ in range(10):
            try:
                return tuple(self._periods)
            except RuntimeError:  # appended to by the loop thread meanwhile: copy again
                continue
        return ()

    @property
    def stereo(self) -> Stereo | None:
        """The active stereo model (None before an orientation is loaded)."""
        return self._u.st.stereo

    @property
    def orientation_id(self) -> int | None:
        """Id of the active orientation version in the store."""
        return self._u.st.orientation_id

    @property
    def running(self) -> bool:
        """True while the control loop runs."""
        return (self._thread is not None and self._thread.is_alive()
                and not self._done.is_set())

    def start(self) -> None:
        """Start the loop thread (connects, reads the stages, initialises bumplessly)."""
        if self._thread is not None:
            raise RuntimeError("controller already started")
        self._thread = threading.Thread(target=self._thread_main, name="dsplotter-loop",
                                        daemon=True)
        self._thread.start()

    def wait_ready(self, timeout_s: float) -> bool:
        """Wait until the devices answered and cycles run; False on timeout or loop exit."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self._ready.wait(0.05):
                return True
            if self._done.is_set():
                return False
        return self._ready.is_set()

    def request_stop(self) -> None:
        """Ask the loop to stop the stages and exit (thread-safe, returns at once)."""
        self._stop_requested.set()

    def join(self, timeout_s: float = 10.0) -> bool:
        """Wait for the loop thread to end; True if it did."""
        return self._done.wait(timeout_s)

    def healthy(self) -> bool:
        """The systemd watchdog condition: the loop is not stuck (its snapshot is fresh: newer
        than 0.5 s or 20 periods) and either no fault is latched or the latched fault is safe
        (`Snapshot.fault_safe`: recorded durably, STOP reached every stage or a silent stage's
        own watchdog ran out). Late cycles and silent devices are no reason by themselves:
        while a latched fault is safe the pings go on."""
        s = self._snapshot
        fresh = (self._clock() - s.t_mono_s) < max(0.5, 20 * self.period_s)
        return (self.running and self._ready.is_set() and fresh
                and (s.state != "fault" or s.fault_safe))

    def arm_period_trip(self) -> None:
        """Start-up is over (the daemon calls it once ready): from the next cycle, a period
        longer than `loop.max_period_ms` latches a fault. Until then long periods are only
        counted (start-up on a busy machine takes seconds: the API process starting, imports).
        Thread-safe."""
        self._period_trip_armed = True

    async def submit(self, cmd: Any, timeout_s: float = 10.0) -> CommandResult:
        """Queue a command for the next cycle boundary; returns its result (after the snapshot
        showing its effect, `result.seq`, was published) or raises CommandRejected (409 state
        conflict, 422 impossible parameters, 503 not running)."""
        if not self.running or self._stop_requested.is_set():
            raise CommandRejected("the control loop is not running", 503)
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[CommandResult] = loop.create_future()
        self._queue.put(Pending(cmd, loop, fut))
        try:
            return await asyncio.wait_for(asyncio.shield(fut), timeout_s)
        except TimeoutError:
            raise CommandRejected("the control loop did not answer in time", 503) from None

    async def load_orientation(self, doc: dict[str, Any]) -> CommandResult:
        """Validate an orientation document (service.orientation_schema.OrientationModel), store
        it as a new version and make it active at the next cycle boundary (bumpless: the stages
        do not move, the model point is re-derived). Raises CommandRejected (422 for a bad or
        degenerate orientation, 409/503 from the loop); a rejected orientation is stored but
        never marked applied, so it is not restored at the next start."""
        from pydantic import ValidationError

        from service.orientation_schema import OrientationModel, format_validation_error

        try:
            model = OrientationModel.model_validate(doc)
            stereo = model.to_solver()
        except ValidationError as e:
            raise CommandRejected(f"invalid orientation: {format_validation_error(e)}",
                                  422) from None
        except SolverError as e:
            raise CommandRejected(f"invalid orientation: {e}", 422) from None
        oid = await self.points.save_orientation(model.model_dump(mode="json"))
        return await self.submit(ApplyOrientation(oid, stereo))

    async def run_here(self) -> None:
        """Run the loop in the caller's event loop instead of its own thread (the alternative
        measured by bench/service_threading.py; the daemon uses `start()`)."""
        if self._thread is not None:
            raise RuntimeError("controller already started")
        self._thread = threading.current_thread()
        try:
            await self._main()
        finally:
            self._done.set()

    # ================================================================== loop thread
    def _thread_main(self) -> None:
        try:
            # precise timers (select(2), microseconds) instead of epoll's 1 ms rounding: see
            # drivers.eventloop and _sleep_until
            with asyncio.Runner(loop_factory=new_event_loop) as runner:
                runner.run(self._main())
        except Exception as e:  # pragma: no cover - reported through exit_error
            log.exception("control loop crashed")
            self.exit_error = f"control loop crashed: {e!r}"
        finally:
            self._done.set()

    async def _main(self) -> None:
        try:
            await self._inst.connect()
            if await self._startup():
                await self._run()
        except Exception as e:
            log.exception("control loop failed")
            self.exit_error = f"control loop failed: {e!r}"
        finally:
            self._send_replies()
            await self._shutdown()
            self._drain_commands(reject="the daemon is shutting down")
            self._publish(self._clock())
            await self._inst.close()

    async def _run(self) -> None:
        period = self.period_s
        next_t = self._clock()
        last_start = next_t
        max_free = self.config.loop.rtu_max_period_s
        r = self._readings
        typical = period  # the smoothed period (`cycle_dt`)
        while not self._stop_requested.is_set():
            start = self._clock()
            if self._cycles:
                self._periods.append(start - last_start)
            r.period_s = start - last_start if self._cycles else 0.0
            dt, typical = (cycle_dt(start - last_start, typical, period, self._free_running,
                                    max_free) if self._cycles else (period, typical))
            last_start = start
            try:
                await self._cycle(start, dt if dt > 0 else period)
            except Exception as e:  # a bug must stop the stages, not kill the loop
                if self._u.st.state != "fault":
                    log.exception("control cycle failed")
                self._u.latch(f"internal error in the control cycle: {e!r}", self._wall())
                self._perform(self._u.events)
            end = self._clock()
            self._busy.append(end - start)
            self._cycles += 1
            if not self._ready.is_set() and self._u.st.state != "starting":
                self._ready.set()
            next_t, r.overran = next_cycle_start(next_t, start, end, period,
                                                 self._free_running, max_free)
            if self._cycles % 50 == 0:
                self._update_stats()
            await self._sleep_until(next_t)

    async def _cycle(self, now: float, dt: float) -> None:
        """One cycle: read -> update -> write (see the module docstring)."""
        r = await self._read(now)
        out = self._u.step(r, now, self._wall(), dt)
        self._issue_stages(out.control, out.setpoints, out.velocities, out.latch_by_s)
        u = self._u
        if u.events:
            self._perform(u.events)
        self._publish(now)
        if u.replies:  # answers go out after the snapshot that shows their effect
            self._send_replies()

    # ---------------------------------------------------------------- read
    async def _read(self, now: float) -> Readings:
        """The encoder reading at this cycle's deadline and the previous cycle's stage
        exchanges (on a bus shared with the encoders the stages first: the last exchanges
        finish before the encoder slot starts, and its deadline counts from then), the
        commands and the store's answers.
        One budget per cycle (config.deadline_offsets_s): every exchange has a deadline, the
        drivers retry only while time is left, so a silent device costs at most its slot."""
        r = self._readings
        if self._stage_shares_enc_bus:
            await self._collect_stages(r)
            # the encoder slot starts when the bus is free: the stage exchanges (issued by the
            # last cycle, slots of their own from their issue) may still have been running at
            # `now`; counted from `now`, slow but answering stages on a loaded machine left the
            # encoders a few ms ("FC04: no reply within 0.004 s") and that miss was booked as
            # the encoders' silence (lost contact latched at start-up and in the e2e suite)
            r.enc_issue_s = self._clock()
            enc_job = self._inst.encoders.read(r.enc_issue_s + self.deadline_offsets_s[0])
            r.enc, r.enc_error, r.enc_kind, lat = self._book(self._dev_enc,
                                                             await self._timed(enc_job))
        else:
            r.enc_issue_s = now
            enc_job = self._inst.encoders.read(now + self.deadline_offsets_s[0])
            r.enc, r.enc_error, r.enc_kind, lat = self._book(self._dev_enc,
                                                             await self._timed(enc_job))
            await self._collect_stages(r)
        r.enc_done_s = r.enc_issue_s + lat
        r.t_s = self._clock()
        r.fault_saved_token = self._fault_saved_token
        r.period_trip_armed = self._period_trip_armed
        # the empty() checks spare the per-cycle queue.Empty exceptions
        r.commands.clear()
        if not self._queue.empty():
            self._take_commands(r.commands)
        r.acks.clear()
        if not self._acks.empty():
            self._take_acks(r.acks)
        return r

    async def _collect_stages(self, r: Readings) -> None:
        """Wait for the stage exchanges in flight (normally already done) and book them into
        `r` (samples None if failed; `stages_in` False if none was in flight)."""
        fl = self._inflight
        if fl is None:
            r.stages_in = False
            r.left = r.right = None
            r.sent_setpoints = None
            r.effect = None
            return
        self._inflight = None
        r.stages_in = True
        r.sent_control, r.sent_setpoints, r.stage_issue_s = fl.control, fl.setpoints, fl.issued_s
        r.left, r.left_error, r.left_kind, lat = self._book(self._dev_left, await fl.left)
        r.left_done_s = fl.issued_s + lat
        r.right, r.right_error, r.right_kind, lat = self._book(self._dev_right, await fl.right)
        r.right_done_s = fl.issued_s + lat
        if self._latch is not None:
            # what the exchange wrote was pending when it read the actual positions: the
            # stages were following the setpoints of the last latch before it
            r.effect = self._in_effect
            r.latched_s = 0.0
            r.latch_skipped = self._latch_held_issue_s == fl.issued_s
            if self._latched_s > fl.issued_s:  # its latch went out (the right task sent it)
                self._in_effect = (fl.setpoints, fl.velocities, self._latched_s)
                r.latched_s = self._latched_s
        else:
            r.effect = None
            r.latched_s, r.latch_skipped = 0.0, False

    def _take_commands(self, out: list[Pending]) -> None:
        for _ in range(MAX_COMMANDS_PER_CYCLE):  # a flood waits for later cycles
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                return

    def _take_acks(self, out: list[tuple[Any, int | None, BaseException | None]]) -> None:
        while True:
            try:
                out.append(self._acks.get_nowait())
            except queue.Empty:
                return

    def _book(self, dev: DeviceStats, res: tuple[Any, str | None, float, str]
              ) -> tuple[Any, str, str, float]:
        """Book one finished transaction `(value, error, latency_s, kind)` into the device's
        statistics; (the value or None if it failed, the error or "", its kind or "",
        latency_s)."""
        val, err, lat, kind = res
        dev.transactions += 1
        dev.latency_ms = lat * 1000.0
        if err is not None:
            dev.ok = False
            dev.consecutive_errors += 1
            dev.errors += 1
            dev.last_error = err
            return None, err, kind, lat
        dev.ok = True
        dev.consecutive_errors = 0
        if isinstance(val, StageSample):
            dev.status_x, dev.status_y, dev.alarm_code = (val.status_x, val.status_y,
                                                          val.alarm_code)
        elif isinstance(val, EncoderSample):
            dev.status_x = int(val.foot_switch)
        return val, "", "", lat

    async def _timed(self, job: Awaitable[Any]) -> tuple[Any, str | None, float, str]:
        """(value, None, latency_s, "") or (None, the error, latency_s, its kind)."""
        t0 = time.perf_counter()
        try:
            val = await job
            return val, None, time.perf_counter() - t0, ""
        except DriverError as e:
            return None, str(e), time.perf_counter() - t0, e.kind
        except Exception as e:  # a driver bug must not kill the loop: it is a device error
            log.exception("unexpected device error")
            return None, f"unexpected error: {e!r}", time.perf_counter() - t0, "error"

    async def _exchange_all(self, deadline: float | tuple[float, float, float] | None,
                            control: int, setpoints: tuple[float, ...] | None
                            ) -> tuple[EncoderSample | None, StageSample | None,
                                       StageSample | None]:
        """One concurrent transaction per device outside the cycle (start-up, shutdown);
        failures are booked into the statistics. `deadline`: one for all, or per device
        (encoders, left, right), monotonic s."""
        inst = self._inst
        d_enc, d_left, d_right = (deadline if isinstance(deadline, tuple)
                                  else (deadline, deadline, deadline))
        if setpoints is None:
            jobs: tuple[Awaitable[Any], ...] = (inst.encoders.read(d_enc),
                                                inst.left.read(d_left),
                                                inst.right.read(d_right))
        else:
            sp = setpoints
            jobs = (inst.encoders.read(d_enc),
                    inst.left.exchange(sp[0], sp[1], control, d_left),
                    inst.right.exchange(sp[2], sp[3], control, d_right))
        res = await asyncio.gather(*(self._timed(j) for j in jobs))
        if setpoints is not None and self._latch is not None:
            await self._send_latch(d_right)
        out = [self._book(dev, x)[0] for dev, x in zip(self._devs.values(), res, strict=True)]
        return out[0], out[1], out[2]

    # ---------------------------------------------------------------- write
    def _issue_stages(self, control: int, setpoints: Quad,
                      velocities: Quad | None = None, latch_by_s: float | None = None) -> None:
        """Start both stage exchanges (FC23, or FC16 + FC03; the buses concurrently) with
        `setpoints` (mm) and `control`, without waiting for them: they run while the loop
        publishes, sleeps and reads the next cycle's encoders (`_collect_stages`).
        `velocities` (mm/s): the feed-forward, passed only when a stage has `feed_forward`;
        `latch_by_s`: the broadcast latch is held back if it would go out after it."""
        inst = self._inst
        now = self._clock()
        o_left, o_right = self.stage_deadline_offsets_s
        sp = setpoints
        loop = asyncio.get_running_loop()  # two tasks, no gather future around them
        v = (0.0, 0.0, 0.0, 0.0)
        if self._feed_forward:
            v = velocities or v
            jl = inst.left.exchange(sp[0], sp[1], control, now + o_left, (v[0], v[1]))
            jr = inst.right.exchange(sp[2], sp[3], control, now + o_right, (v[2], v[3]))
        else:
            jl = inst.left.exchange(sp[0], sp[1], control, now + o_left)
            jr = inst.right.exchange(sp[2], sp[3], control, now + o_right)
        tl = loop.create_task(self._timed(jl))
        if self._latch is not None:  # the right exchange's task sends the latch after both
            jr = self._then_latch(jr, tl, now + o_right, latch_by_s, now)
        self._inflight = _Inflight(tl, loop.create_task(self._timed(jr)), control, sp, now, v)

    async def _send_latch(self, deadline_s: float | None) -> None:
        """The broadcast latch; a failure is counted and logged, never raised: a stage that
        missed it keeps its last setpoints, and its comm watchdog stops it if that lasts."""
        if self._latch is None:
            return
        try:
            await self._latch(deadline_s)
            self.latches += 1
            self._latched_s = self._clock()
        except DriverError as e:
            self.latch_errors += 1
            log.debug("broadcast latch failed: %s", e)
        except Exception:  # a driver bug must not kill the loop
            self.latch_errors += 1
            log.exception("broadcast latch failed")

    async def _then_latch(self, job: Awaitable[Any], other: asyncio.Task[Any],
                          deadline_s: float, latch_by_s: float | None = None,
                          issued_s: float = 0.0) -> Any:
        """`job` (the right exchange), then, once `other` (the left one) is done too, the
        latch: its time counts into the right exchange's round trip (the bus schedule). Past
        `latch_by_s` it is held back (counted): the stages keep following the last latched
        setpoints, the next cycle's overwrite these pending ones."""
        try:
            return await job
        finally:
            task = asyncio.current_task()
            if task is None or not task.cancelling():  # (never cancelled today)
                await asyncio.wait((other,))
                if latch_by_s is not None and self._clock() > latch_by_s:
                    self.latches_held += 1
                    self._latch_held_issue_s = issued_s
                else:
                    await self._send_latch(deadline_s)

    def _perform(self, events: list[Event]) -> None:
        """The update's store writes, in order (never blocking: the store's writer thread)."""
        for ev in events:
            try:
                if isinstance(ev, SavePoint):
                    self._save_point(ev)
                elif isinstance(ev, SaveFault):
                    self._save_fault(ev)
                elif isinstance(ev, ClearFault):
                    self.points.clear_fault()
                elif isinstance(ev, MarkApplied):
                    self.points.mark_applied(ev.orientation_id)
                elif isinstance(ev, SaveFeature):  # service/features.py
                    self.points.submit_feature(ev.kind, ev.arg, ev.done)
                elif isinstance(ev, AlarmCleared):
                    log.warning("%s: comm-watchdog alarm (code %d) found at start, cleared "
                                "(the stage did not hear from the daemon while it was down "
                                "or starting)", ev.device, ev.code)
            except Exception as e:  # the store is closed or broken: the loop goes on
                log.error("store write %s failed: %s", type(ev).__name__, e)
        events.clear()

    def _save_fault(self, ev: SaveFault) -> None:
        token = ev.token

        def saved(_res: Any, err: BaseException | None) -> None:  # on the writer thread
            if err is None:
                self._fault_saved_token = token
            else:
                log.error("the latched fault could not be recorded: %s", err)

        try:
            self.points.save_fault(ev.fault, saved)
        except Exception as e:
            log.error("the latched fault could not be recorded: %s", e)

    def _save_point(self, ev: SavePoint) -> None:
        pending, rec = ev.pending, ev.record
        acks = self._acks

        def done(pid: Any, err: BaseException | None) -> None:  # on the writer thread
            acks.put((pending, pid, err))
            if pending is not None:
                if err is not None:
                    self._settle(pending, None, CommandRejected(f"not recorded: {err}", 500))
                else:
                    self._settle(pending, CommandResult(
                        message=f"point {pid} recorded", seq=rec.seq,
                        data={"point_id": pid, "point": rec}), None)

        try:
            self.points.submit_point(rec, done)
        except Exception as e:
            if pending is not None:
                self._settle(pending, None, CommandRejected(f"not recorded: {e}", 503))

    def _send_replies(self) -> None:
        replies: list[Reply] = self._u.replies
        for p, res, err in replies:
            self._settle(p, res, err)
        replies.clear()

    def _drain_commands(self, reject: str) -> None:
        while True:
            try:
                p = self._queue.get_nowait()
            except queue.Empty:
                return
            self._settle(p, None, CommandRejected(reject, 503))

    @staticmethod
    def _settle(p: Pending, res: CommandResult | None, err: BaseException | None) -> None:
        def go() -> None:
            if p.future.done():
                return
            if err is not None:
                p.future.set_exception(err)
            else:
                p.future.set_result(res)  # type: ignore[arg-type]
        with contextlib.suppress(RuntimeError):  # the submitter's loop may be closed
            p.loop.call_soon_threadsafe(go)

    def _coords(self, slot: int, src: tuple[float, ...]) -> StageCoords:
        """`StageCoords(*src)`, reused while `src` is the same tuple object."""
        last_src, last = self._pub_coords[slot]
        if last_src is src:
            return last
        c = StageCoords(*src)
        self._pub_coords[slot] = (src, c)
        return c

    def _publish(self, now: float) -> None:
        # the snapshot is new every cycle; its immutable parts whose sources did not change
        # (the same solution, mode, known, stage tuples, recording state) are the last ones
        u = self._u
        st, fault = u.st, u.fault
        st.seq += 1
        sol = st.solution
        if sol is not self._pub_sol:
            self._pub_sol = sol
            self._pub_model = (ModelPoint(sol.x_m, sol.y_m, sol.z_m, sol.model_valid)
                               if sol is not None else ModelPoint())
            self._pub_precision = snapshot_precision(sol)
        mode, known = st.mode, st.known
        src = self._pub_known_src
        if src[0] is not mode or src[1] is not known:
            names = tuple(mode.known_names) if mode is not None else ()
            self._pub_known = tuple(zip(names, known, strict=False))
            self._pub_known_src = (mode, known)
        r = u.recorder
        key = (r.mode, r.active, r.interval_s, r.distance_m, r.label, r.code, r.committed,
               r.last_id)
        if key != self._pub_rec_key:
            self._pub_rec_key = key
            self._pub_rec = RecordingState(*key)
        d_enc, d_left, d_right = self._dev_enc, self._dev_left, self._dev_right
        comm = u.comm.devs
        self._snapshot = Snapshot(
            seq=st.seq, t_mono_s=now, t_wall_s=self._wall(),
            state=st.state, mode=st.mode_name, mode_params=st.mode_params,
            known=self._pub_known, model=self._pub_model,
            target=self._coords(0, st.target), commanded=self._coords(1, st.commanded),
            actual=self._coords(2, st.actual),
            yparallax_um=sol.yparallax_um if sol is not None else 0.0,
            known_set=sol.known_set if sol is not None else "",
            fault=fault.reason, fault_t_wall_s=fault.t_wall_s, fault_seq=fault.seq,
            fault_restored=fault.restored,
            fault_safe=st.state == "fault" and fault.safe,
            solver_error=st.solver_error, foot_switch=st.foot_switch,
            sensitivity=self._pub_precision[0], ground_m_per_um=self._pub_precision[1],
            orientation_id=st.orientation_id,
            devices=(d_enc.frozen(comm["encoders"]), d_left.frozen(comm["left_stage"]),
                     d_right.frozen(comm["right_stage"])),
            loop=self._stats, recording=self._pub_rec, enabled=st.enabled)

    # ---------------------------------------------------------------- timing, statistics
    async def _sleep_until(self, t: float) -> None:
        """Sleep until monotonic time `t` (s). Precise only because the loop thread runs on
        drivers.eventloop's select(2) loop: on asyncio's default epoll loop every timeout is
        rounded up to whole milliseconds, a 0.3 ms sleep lasts ~1.1 ms, and that alone held a
        1 kHz loop near 580 Hz with a period p50 of 1.74 ms (bench/loop.py,
        docs/PERFORMANCE.md)."""
        delay = t - self._clock()
        await asyncio.sleep(delay if delay > 0 else 0)

    def _update_stats(self) -> None:
        per = sorted(self._periods)
        busy = list(self._busy)
        n_busy = len(busy)
        # busy p99 = the same nearest-rank sample as pct(sorted(busy), 0.99), without the sort
        busy_p99_ms = (heapq.nlargest(n_busy - min(n_busy - 1, int(0.99 * n_busy)), busy)[-1]
                       * 1000.0 if busy else 0.0)

        def pct(v: list[float], q: float) -> float:
            return v[min(len(v) - 1, int(q * len(v)))] * 1000.0 if v else 0.0

        mean = statistics.fmean(per) if per else 0.0
        st, periods = self._u.st, self._u.periods
        self._stats = LoopStats(
            cycles=self._cycles, nominal_period_ms=self.period_s * 1000.0,
            rate_hz=(1.0 / mean) if mean > 0 else 0.0,
            period_p50_ms=pct(per, 0.5), period_p99_ms=pct(per, 0.99),
            period_max_ms=(per[-1] * 1000.0) if per else 0.0, busy_p99_ms=busy_p99_ms,
            overruns=periods.overruns, consecutive_overruns=periods.consecutive,
            solver_errors=st.solver_errors, limit_clips=st.limit_clips,
            longest_period_ms=periods.longest_s * 1000.0,
            max_period_ms=self.config.max_period_s * 1000.0,
            comm_loss_trip_ms=self.config.comm_loss_trip_s * 1000.0,
            broadcast_latch=self._latch is not None, latches=self.latches,
            latch_errors=self.latch_errors, latches_held=self.latches_held,
            feed_forward=self._feed_forward)
        # the driver counters of one device per call, in turn: each refresh sorts its 1024
        # latency samples, and three at once made one cycle in 50 ~0.3 ms longer
        k = self._refresh_next
        self._refresh_next = (k + 1) % 3
        dev = (self._dev_enc, self._dev_left, self._dev_right)[k]
        port = (self._inst.encoders, self._inst.left, self._inst.right)[k]
        try:
            dev.refresh(port, self._cycles)
        except Exception:  # statistics must never stop the loop
            log.exception("device statistics of %s failed", dev.name)

    # ---------------------------------------------------------------- start-up, shutdown
    async def _startup(self) -> bool:
        """Configure the stage watchdogs, then read every device until all answer; initialise
        the setpoints and the mode from the actual positions. False if stopped meanwhile."""
        cfg = self.config
        inst = self._inst
        while not self._stop_requested.is_set():
            now = self._clock()
            deadline = now + max(0.2, 4 * self.period_s)
            try:
                await asyncio.gather(
                    inst.left.configure(cfg.stage_watchdog_ms, deadline),
                    inst.right.configure(cfg.stage_watchdog_ms, deadline))
                enc, left, right = await self._exchange_all(deadline, 0, None)
            except DriverError as e:
                for d in self._devs.values():
                    d.ok, d.last_error = False, str(e)
                enc = left = right = None
            self._drain_commands(reject="the controller is still starting (devices not ready)")
            if enc is not None and left is not None and right is not None:
                self._u.start(enc, left, right, self._clock(), self._wall())
                self._perform(self._u.events)
                self._u.replies.clear()
                return True
            self._publish(now)
            await asyncio.sleep(0.2)
        return False

    async def _shutdown(self) -> None:
        """Stop the stages: brake to rest (bounded), then write STOP with the enable bit off."""
        u = self._u
        st = u.st
        if self._inflight is not None:  # the last cycle's stage exchanges end first
            r = self._readings
            await self._collect_stages(r)
            if st.state == "fault":
                for name, sample, err, kind in (
                        ("left_stage", r.left, r.left_error, r.left_kind),
                        ("right_stage", r.right, r.right_error, r.right_kind)):
                    u.comm.note(name, sample is not None, err, kind, self._clock(),
                                r.stage_issue_s, self._clock())
                u.fault.update_safety(self._clock(), r.sent_control, r.left, r.right,
                                      u.comm.last_ok_s, self._fault_saved_token)
            u._take_actual(r.left, r.right)
        if st.state == "starting":
            st.state = "stopped"
            return
        if st.state == "running" and st.enabled:
            st.braking = True
            limit = int(2.0 / self.period_s) + 1
            safety = u.motion.safety
            for _ in range(limit):
                now = self._clock()
                st.commanded = safety.brake(self.period_s)
                await self._exchange_all(now + max(self.period_s, 0.05), CONTROL_ENABLE,
                                         st.commanded)
                if safety.at_rest:
                    break
                await asyncio.sleep(self.period_s)
        st.enabled = False
        st.state = "stopped"
        now = self._clock()
        await self._exchange_all(now + 0.2, CONTROL_STOP, st.commanded)
        if not self._acks.empty():
            acks: list[tuple[Any, int | None, BaseException | None]] = []
            self._take_acks(acks)
            u.recorder.acks(acks)
