"""Modbus transports of the simulator: pymodbus TCP servers and an RTU frame loop on a pty or a
serial port.

Register access goes through pymodbus 3.16's simulator datastore (``SimDevice``/``SimData`` with an
``action=`` callback) for both transports: the action syncs the world, checks the access, applies
writes to the device model and refreshes the register block from it.

- TCP: one ``pymodbus.server.ModbusTcpServer`` per device on 127.0.0.1 (any unit id answers).
  Frame faults hook in a subclass of pymodbus's ``ServerRequestHandler``.
- RTU: our own frame loop on the pty master (or a given serial port), using pymodbus's
  ``FramerRTU`` and ``DecodePDU`` to decode requests and encode responses. pymodbus's serial server
  cannot open the master side of a pty, has no wire-time emulation and no hooks for corrupting or
  withholding a response, so this loop does it: several devices per bus by device id, requests for
  other ids ignored (RS-485), broadcast (id 0) writes without a response, responses held back by the
  wire time (``hil_tests.sim.wiretime``; written by the bus's writer thread after ``time.sleep`` to
  the deadline) and frame faults applied.
- FC02 (discrete inputs) is answered by ``SimContext`` from the encoder model (the foot switch).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import os
import random
import time
import tty
from dataclasses import dataclass, field
from typing import Any

from pymodbus.constants import ExcCodes
from pymodbus.framer import FramerRTU
from pymodbus.pdu import DecodePDU, ExceptionResponse, ModbusPDU
from pymodbus.pdu.register_message import WriteMultipleRegistersRequest
from pymodbus.server import ModbusTcpServer
from pymodbus.server.requesthandler import ServerRequestHandler
from pymodbus.simulator import DataType, SimData, SimDevice
from pymodbus.simulator.simcore import SimCore

from hil_tests.sim.devices import DeviceModel, EncoderModel, StageModel
from hil_tests.sim.faults import ActiveFault
from hil_tests.sim.scenario import RtuBusSpec
from hil_tests.sim.wiretime import response_delay_s
from hil_tests.sim.world import World

log = logging.getLogger("dsplotter.sim")

#: A partial RTU frame older than this (seconds without new bytes) is discarded.
RTU_STALE_S = 0.05


def build_sim_device(world: World, name: str, device_id: int, transport: str) -> SimDevice:
    """A pymodbus ``SimDevice`` serving device ``name``'s register map from the world's model."""
    model = world.devices[name]
    simdata = [SimData(address=spec.address, count=spec.width, values=0,
                       datatype=DataType.REGISTERS) for spec in model.rmap.fields.values()]
    fc23 = (not isinstance(model, StageModel) or model.spec.fc23) and getattr(
        model, "FC23", True)  # a model whose device has no FC23 (hil_tests/sim/iai.py)

    async def action(fc: int, start_address: int, address: int, count: int,
                     registers: list[int], set_values: list[int] | list[bool] | None
                     ) -> ExcCodes | None:
        return access(world, model, transport, fc23, fc, start_address, address, count,
                      registers, set_values)

    return SimDevice(id=device_id, simdata=simdata, action=action)


def access(world: World, model: DeviceModel, transport: str, fc23: bool, fc: int,
           start_address: int, address: int, count: int, registers: list[int],
           set_values: list[int] | list[bool] | None) -> ExcCodes | None:
    """The datastore action: sync, check, apply a write, refresh the block from the model."""
    with world.lock:
        world.sync()
        if fc == 23 and not fc23:
            return ExcCodes.ILLEGAL_FUNCTION
        writing = set_values is not None
        code = model.check_access(fc, address, count, writing)
        if code is None and writing:
            # the write takes effect at its arrival, not at the last physics step before it:
            # a drive's servo cycle is far below the 1 ms step, and a setpoint stamped up to
            # 1 ms early moved its feed-forward reference on by up to 1 ms of travel (40 µm at
            # 40 mm/s), each stage by its own phase against the step grid (docs/simulator.md)
            code = model.write(fc, address, [int(v) for v in set_values or []],
                               max(world.wall_s(), world.time_s),
                               transport=transport, log=world.log_write)
        if code is not None:
            return ExcCodes(code)
        if not writing:  # a write's registers are stored by the datastore after this returns
            model.fill(registers, start_address, address, count)
    return None


class SimContext:
    """The datastore handed to pymodbus: ``SimCore`` for registers, plus FC02 (discrete inputs)
    answered from the encoder model (the foot switch, when the scenario serves it as an input)."""

    def __init__(self, core: SimCore, world: World, models: dict[int, DeviceModel]) -> None:
        self.core = core
        self.world = world
        self.models = models  # device id -> model (id 0: any id, as on TCP)
        self._transport: dict[int, str] = {}  # device id -> the RTU bus name (else "tcp")

    async def async_getValues(self, device_id: int, func_code: int, address: int,
                              count: int = 1) -> list[int] | list[bool] | ExcCodes:
        """Read values (the datastore interface of pymodbus 3.16)."""
        if func_code == 2:
            model = self.models.get(device_id, self.models.get(0))
            if not isinstance(model, EncoderModel) or model.spec.foot_switch_input is None:
                return ExcCodes.ILLEGAL_FUNCTION  # a device without discrete inputs
            with self.world.lock:
                self.world.sync()
                bits = model.discrete_inputs(address, count)
            return bits if bits is not None else ExcCodes.ILLEGAL_ADDRESS
        if func_code == 5:  # the echo of a coil write (a device model with coils)
            model = self.models.get(device_id, self.models.get(0))
            state = model.coil(address) if hasattr(model, "coil") else None
            return [bool(state)] if state is not None else ExcCodes.ILLEGAL_ADDRESS
        return await self.core.async_getValues(device_id, func_code, address, count)

    async def async_setValues(self, device_id: int, func_code: int, address: int,
                              values: list[int] | list[bool]) -> ExcCodes | None:
        """Write values; FC05 (write single coil) goes to a device model with coils (an IAI
        ROBO Cylinder: servo, pause, alarm reset), others answer ILLEGAL FUNCTION."""
        if func_code == 5:
            model = self.models.get(device_id, self.models.get(0))
            if not hasattr(model, "write_coil"):
                return ExcCodes.ILLEGAL_FUNCTION
            w = self.world
            with w.lock:
                w.sync()
                code = model.write_coil(address, bool(values[0]), w.time_s,  # type: ignore[union-attr]
                                        transport=self._transport.get(device_id, "tcp"),
                                        log=w.log_write)
            return ExcCodes(code) if code is not None else None
        return await self.core.async_setValues(device_id, func_code, address, values)

    def device_ids(self) -> list[int]:
        """Device ids served."""
        return self.core.device_ids()


def write_at(fd: int, data: bytes, t_mono_s: float) -> None:
    """Block until ``time.monotonic()`` reaches ``t_mono_s``, then write ``data`` to ``fd``.

    Runs on the bus's writer thread: ``time.sleep`` wakes within tens of µs, where an asyncio
    sleep lands up to 1 ms late (epoll timeouts round up to whole milliseconds), and nothing spins.
    """
    wait = t_mono_s - time.monotonic()
    if wait > 0:
        time.sleep(wait)
    os.write(fd, data)


def exception_for(request: ModbusPDU, code: int) -> ExceptionResponse:
    """An exception response to ``request`` with exception code ``code``."""
    resp = ExceptionResponse(request.function_code, code)
    resp.dev_id = request.dev_id
    resp.transaction_id = request.transaction_id
    return resp


def corrupt(frame: bytes, fault: ActiveFault, rng: random.Random) -> bytes:
    """The bytes sent instead of ``frame`` under a corrupting frame fault."""
    kind = fault.spec.kind
    if kind == "bad_crc":
        return frame[:-2] + bytes(b ^ 0xFF for b in frame[-2:])
    if kind == "truncated":
        return frame[: max(1, len(frame) // 2)]
    if kind == "garbage":
        return bytes(rng.randrange(256) for _ in range(fault.spec.garbage_bytes))
    return frame


# --------------------------------------------------------------------------------------------------
# TCP


class _FaultyHandler(ServerRequestHandler):
    """pymodbus's per-connection request handler with frame faults applied before answering."""

    def __init__(self, owner: SimTcpServer) -> None:
        super().__init__(owner, owner.trace_packet, owner.trace_pdu, owner.trace_connect)
        self.sim = owner
        self._tasks: set[asyncio.Task[None]] = set()

    def handle_later(self) -> None:
        """Schedule the request on the loop we are on (pymodbus goes through
        ``run_coroutine_threadsafe``, which costs a self-pipe wake-up per request)."""
        task = self.loop.create_task(self.handle_request())
        self._tasks.add(task)  # keep a reference until done (asyncio holds only a weak one)
        task.add_done_callback(self._tasks.discard)

    async def handle_request(self) -> None:
        request = self.last_pdu
        if not request:
            return
        fault = self.sim.world.take_frame_fault(self.sim.device, "tcp")
        if fault is None:
            await super().handle_request()
            return
        kind = fault.spec.kind
        if kind == "no_response":
            return
        if kind == "drop_connection":
            self.close()
            return
        if kind == "exception":
            self.server_send(exception_for(request, fault.spec.code or 4), self.last_addr)
            return
        response = await request.datastore_update(self.server.context, request.dev_id)
        response.transaction_id = request.transaction_id
        response.dev_id = request.dev_id
        frame = self.framer.buildFrame(response)
        with self.sim.world.lock:
            data = corrupt(frame, fault, self.sim.rng)
        self.send(data)


class SimTcpServer(ModbusTcpServer):
    """One simulated device on its own TCP port (127.0.0.1)."""

    def __init__(self, world: World, device: str, port: int, rng: random.Random) -> None:
        self.world = world
        self.device = device
        self.rng = rng
        super().__init__(build_sim_device(world, device, 0, "tcp"), address=("127.0.0.1", port))
        assert isinstance(self.context, SimCore)
        self.context = SimContext(self.context, world, {0: world.devices[device]})  # type: ignore[assignment]

    def callback_new_connection(self) -> _FaultyHandler:
        return _FaultyHandler(self)

    async def start(self) -> int:
        """Listen; returns the bound port."""
        await self.serve_forever(background=True)
        sockets = getattr(self.transport, "sockets", None)
        if not sockets:
            raise RuntimeError(f"TCP server for {self.device!r} did not bind")
        return int(sockets[0].getsockname()[1])


# --------------------------------------------------------------------------------------------------
# RTU


@dataclass(slots=True)
class RtuStats:
    """Counters of one RTU bus (readable through the control interface)."""

    requests: int = 0
    responses: int = 0
    ignored: int = 0  # other device ids, broadcasts
    broadcasts: int = 0  # requests to unit 0 (no response)
    bad_frames: int = 0  # CRC errors, undecodable PDUs, stale partial frames
    last_delay_s: float = 0.0  # scheduled wire delay of the last response
    last_request_bytes: int = 0
    last_response_bytes: int = 0
    #: responses by "function code:request bytes:response bytes" (the wire mix, bench.rtu_drives)
    frames: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {k: (dict(v) if isinstance(v := getattr(self, k), dict) else v)
                for k in self.__slots__}


@dataclass
class RtuBusServer:
    """An RTU bus served on a pty the simulator creates (or on a serial port path it is given)."""

    world: World
    spec: RtuBusSpec
    device_ids: dict[int, str]  # id -> device name
    rng: random.Random
    path: str = ""
    stats: RtuStats = field(default_factory=RtuStats)

    def __post_init__(self) -> None:
        self.core = SimContext(
            SimCore([build_sim_device(self.world, name, did, self.spec.name)
                     for did, name in self.device_ids.items()]),
            self.world, {did: self.world.devices[name] for did, name in self.device_ids.items()})
        self.core._transport = dict.fromkeys(self.device_ids, self.spec.name)
        self.framer = FramerRTU(DecodePDU(True))
        self.buf = b""
        self.last_rx_s = 0.0
        self.queue: asyncio.Queue[tuple[float, int, ModbusPDU]] = asyncio.Queue()
        self.fd = -1
        self._keep_fd = -1
        self._serial: Any = None
        self._task: asyncio.Task[None] | None = None
        self.wire_time = False  # resolved at start (auto: pty yes, real serial port no)
        self._writer = concurrent.futures.ThreadPoolExecutor(
            max_workers=1, thread_name_prefix=f"rtu-{self.spec.name}")

    async def start(self) -> str:
        """Open the port (or create the pty); returns the daemon-side path."""
        if self.spec.port:
            import serial  # pyserial

            self._serial = serial.Serial(
                self.spec.port, baudrate=self.spec.baudrate, parity=self.spec.parity,
                stopbits=self.spec.stopbits, bytesize=self.spec.bytesize, timeout=0)
            self.fd = self._serial.fileno()
            self.path = self.spec.port
        else:
            master, slave = os.openpty()
            tty.setraw(slave)
            self.fd, self._keep_fd = master, slave  # holding the slave open keeps the pty alive
            self.path = os.ttyname(slave)
        os.set_blocking(self.fd, False)
        self.wire_time = self.spec.wire_time if self.spec.wire_time is not None else (
            os.path.realpath(self.path).startswith("/dev/pts/"))
        loop = asyncio.get_running_loop()
        loop.add_reader(self.fd, self._on_readable)
        self._task = asyncio.create_task(self._serve(), name=f"rtu {self.spec.name}")
        return self.path

    async def stop(self) -> None:
        """Stop serving and close the port."""
        with contextlib.suppress(Exception):
            asyncio.get_running_loop().remove_reader(self.fd)
        if self._task:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        self._writer.shutdown(wait=True, cancel_futures=True)
        if self._serial is not None:
            self._serial.close()
        else:
            for fd in (self.fd, self._keep_fd):
                with contextlib.suppress(OSError):
                    os.close(fd)

    def _on_readable(self) -> None:
        try:
            data = os.read(self.fd, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return  # EIO: no slave side open right now
        if not data:
            return
        now = time.monotonic()
        if self.buf and now - self.last_rx_s > RTU_STALE_S:
            self.stats.bad_frames += 1
            self.buf = b""
        self.last_rx_s = now
        self.buf += data
        self._parse(now)

    def _parse(self, now: float) -> None:
        while self.buf:
            used, dev_id, _tid, pdu_bytes = self.framer.decode(self.buf)
            if not used:
                b = self.buf
                if (len(b) >= 4 and FramerRTU.check_CRC(b[:-2], int.from_bytes(b[-2:], "big"))
                        and self.framer.decoder.lookupPduClass(b) is None):
                    # a whole frame with a function code we do not serve: ILLEGAL FUNCTION
                    exc = ExceptionResponse(b[1] & 0x7F, ExcCodes.ILLEGAL_FUNCTION)
                    exc.dev_id = b[0]
                    self.buf = b""
                    self.queue.put_nowait((now, len(b), exc))
                return
            if not pdu_bytes:  # CRC error: FramerRTU drops the buffer, like a device would
                self.stats.bad_frames += 1
                self.buf = b""
                return
            # FramerRTU reports the whole buffer as used; keep what follows the frame
            start = self.buf.find(bytes([dev_id]) + pdu_bytes)
            self.buf = self.buf[start + len(pdu_bytes) + 3:] if start >= 0 else b""
            pdu = self.framer.decoder.decode(pdu_bytes)
            if pdu is None:
                self.stats.bad_frames += 1
                continue
            pdu.dev_id = dev_id
            pdu.transaction_id = 0
            self.queue.put_nowait((now, len(pdu_bytes) + 3, pdu))

    async def _serve(self) -> None:
        while True:
            t_rx, req_len, pdu = await self.queue.get()
            try:
                await self._answer(t_rx, req_len, pdu)
            except Exception:  # a bad request must not kill the bus
                log.exception("rtu %s: request failed", self.spec.name)

    def broadcast_write(self, address: int, values: list[int]) -> None:
        """An FC16 broadcast: applied to every device of the bus at one scenario time (a
        device whose map has nothing writable there ignores it, as it would on the wire)."""
        world = self.world
        with world.lock:
            world.sync()
            for name in self.device_ids.values():
                model = world.devices[name]
                model.write(16, address, [int(v) & 0xFFFF for v in values], world.time_s,
                            transport="rtu", log=world.log_write)

    async def _answer(self, t_rx: float, req_len: int, request: ModbusPDU) -> None:
        self.stats.requests += 1
        dev_id = request.dev_id
        if dev_id == 0:  # broadcast: every device acts, nobody answers
            if isinstance(request, WriteMultipleRegistersRequest):
                # every device takes it at the same scenario instant (one lock hold, no step
                # between them): the broadcast latch (issue 14) latches all stages at once
                self.broadcast_write(request.address, list(request.registers))
            elif not isinstance(request, ExceptionResponse):
                for did in self.device_ids:
                    await request.datastore_update(self.core, did)
            self.stats.ignored += 1
            self.stats.broadcasts += 1
            return
        name = self.device_ids.get(dev_id)
        if name is None:  # another station's address
            self.stats.ignored += 1
            return
        fault = self.world.take_frame_fault(name, "rtu")
        kind = fault.spec.kind if fault else ""
        if kind == "no_response":
            return
        if isinstance(request, ExceptionResponse):  # prepared answer to an unknown function
            response: ModbusPDU = request
        elif kind == "exception" and fault is not None:
            response = exception_for(request, fault.spec.code or 4)
        else:
            response = await request.datastore_update(self.core, dev_id)
        response.dev_id = dev_id
        response.transaction_id = 0
        frame = self.framer.buildFrame(response)
        if fault is not None and kind != "exception":
            with self.world.lock:
                frame = corrupt(frame, fault, self.rng)
        delay = self.spec.processing_ms / 1000.0
        if self.wire_time:
            delay += response_delay_s(req_len, len(frame), self.spec.baudrate,
                                      self.spec.bytesize, self.spec.parity, self.spec.stopbits)
        self.stats.last_delay_s = delay
        self.stats.last_request_bytes = req_len
        self.stats.last_response_bytes = len(frame)
        key = f"{request.function_code & 0x7F}:{req_len}:{len(frame)}"
        self.stats.frames[key] = self.stats.frames.get(key, 0) + 1
        loop = asyncio.get_running_loop()
        try:  # the next request is taken only once this response is on the line (half duplex)
            if delay > 0:
                await loop.run_in_executor(self._writer, write_at, self.fd, frame, t_rx + delay)
            else:
                os.write(self.fd, frame)
            self.stats.responses += 1
        except OSError as e:
            log.warning("rtu %s: write failed: %s", self.spec.name, e)
