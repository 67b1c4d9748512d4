"""WHILL Model CR / CR2 bridge: ``python -m drivers.whill --port /dev/ttyUSB0 --model cr2``.

Publishes ``whill.state`` (wheel angular speeds from the motor encoders, the command being applied, power,
battery, error code, speed mode) and drives the WHILL from ``control.cmd``, with ``control.manual`` overriding it
while live (valid, younger than 200 ms) -- the same keys and messages as the mock WHILL.

Behaviour (all in the pure ``WhillCore.react``, which returns the command frames to write; the port lives in
``drivers.link.SerialLink``, opened 8N2 at 38400, and ``drivers.common.BridgeCore.step`` writes them):

* start-up, and again whenever the port is re-opened: SetPower(on) (``--power-on at-start``, the default, only at
  the first open; ``always`` also after a re-open; ``never``), the same 200 ms later as the SDK does, then
  StartSendingData(dataset 1, ``--interval-ms``, 50 by default). While the WHILL stays silent the start command is
  repeated every 2 s.
* each dataset-1 frame -> one ``whill.state``: speeds from motor-angle differences over the time counter
  (``--model cr``: ms, 0-200; ``cr2``: 10 ms units, 0-255; see ``drivers.whill_protocol.WheelSpeeds``), stamped
  with the frame's arrival time. The first frame after a (re)start has no speed yet and is published invalid.
* every step (20 Hz, so >= 10 Hz as the WHILL needs: it drops a command after 200 ms): a SetJoystick (or, with
  ``--command velocity``, SetVelocity) from the chosen input: ``control.manual`` if live, else ``control.cmd`` if
  live, else zero (stop; with ``--idle release``, a SetJoystick that hands the chair back to its own
  joystick). Live is the mock WHILL's rule: the latest message is valid and younger than 200 ms, so a stale or
  invalid command becomes a zero joystick within one step (``vehicle.whill.live_command``). Mapping:
  ``drivers.whill_protocol.DriveMapping`` (throttle = speed, steering = path curvature, as on the mock:
  ``vehicle.whill``).
* no valid frame for 1 s (no byte, or bytes that never parse: baud or wiring), or the port down: ``degraded``,
  note says why, ``whill.state`` published invalid at 20 Hz; the joystick keeps going out (zero unless commanded)
  so the chair stops as soon as it hears us again; the port is re-opened after 3 s without a valid frame.
* on exit, a last zero joystick.
"""

from __future__ import annotations

import argparse
import atexit
import logging

from bus.core import Inputs, Out
from bus.shell import node_main

from drivers.common import BridgeCore, Reaction, add_port_args, parse_baud
from drivers.link import Chunk, LinkStatus, SerialLink
from drivers import whill_protocol as W
from units import NS
from vehicle.whill import COMMAND_HOLD_S, live_command

log = logging.getLogger(__name__)


class WhillCore(BridgeCore):
    name = "whill"
    inputs = {"cmd": "control.cmd", "manual": "control.manual"}
    intermittent = ("manual",)  # the joystick is only published while somebody drives with it
    outputs = ("whill.state",)
    rate_hz = 20.0
    # A new command is written to the chair the moment it arrives, not on the next 20 Hz tick (up to 50 ms more
    # between plan and wheels, as the actuator's own wake on a plan removed on its side). The tick stays: it
    # repeats the command, drops a stale one and reads the chair's frames.
    wake_on = ("cmd", "manual")
    # ... but at most one write per WAKE_WRITE_GAP_S between ticks: a flood of commands (a publisher gone wrong)
    # must not queue joystick frames faster than the 38400-baud line carries them (~3.5 kB/s; a frame is 7 bytes),
    # or every later command, a stop included, would wait behind the backlog. 100 Hz at most, ticks included.
    WAKE_WRITE_GAP_S = 0.01

    def __init__(self, link, *, model: str = "cr2", interval_ms: int = 50, codec=None,
                 mapping: W.DriveMapping | None = None, power_on: str = "at-start", silent_s: float = 1.0,
                 restart_every_s: float = 2.0, power_repeat_s: float = 0.2, idle: str = "stop",
                 hold_s: float = COMMAND_HOLD_S):
        self.silent_s = silent_s
        super().__init__(link)
        if power_on not in ("at-start", "always", "never"):
            raise ValueError(f"--power-on {power_on!r}: at-start, always or never")
        if idle not in ("stop", "release"):
            raise ValueError(f"--idle {idle!r}: stop or release")
        self.idle = idle
        self.hold_s = hold_s
        self.model = model
        self.interval_ms = int(interval_ms)
        self.codec = codec or W.make_codec("auto")
        self.mapping = mapping or W.DriveMapping()
        self.power_on = power_on
        self.restart_every_ns = int(restart_every_s * NS)
        self.power_repeat_ns = int(power_repeat_s * NS)
        self.parser = W.FrameParser()
        self.speeds = W.WheelSpeeds(model, interval_ms / 1000.0)
        self._init_due: int | None = None  # when the second half of the start-up sequence is due
        self._last_start_ns: int | None = None
        self.last: W.Dataset1 | None = None
        self.applied = (0.0, 0.0, "none")
        self._opens = 0
        self._power = False
        self._last_drive_write_ns: int | None = None  # the last joystick frame written (WAKE_WRITE_GAP_S)

    # -- start-up ----------------------------------------------------------------------------------------------
    def _startup(self, now_ns: int, opened: bool, writes: list[bytes]) -> None:
        """SetPower(on), again 200 ms later (as the SDK does), then StartSendingData; at every (re)open."""
        if opened:
            self._opens += 1
            self.speeds.reset()
            self._power = self.power_on == "always" or (self.power_on == "at-start" and self._opens == 1)
            if self._power:
                writes.append(self.codec.power(True))
                self.counters["tx.power_on"] += 1
            self._init_due = now_ns + (self.power_repeat_ns if self._power else 0)
        if self._init_due is not None and now_ns >= self._init_due:
            if self._power:
                writes.append(self.codec.power(True))
                self.counters["tx.power_on"] += 1
            self._send_start(now_ns, writes)
            self._init_due = None

    def _send_start(self, now_ns: int, writes: list[bytes]) -> None:
        writes.append(self.codec.start_data(W.DATASET1, self.interval_ms))
        self.counters["tx.start_data"] += 1
        self._last_start_ns = now_ns

    # -- command choice ----------------------------------------------------------------------------------------
    def choose(self, inp: Inputs) -> tuple[float, float, str]:
        """(steering, throttle, source): manual while live, else cmd while live, else stop. Live = the latest
        message is valid and younger than ``hold_s`` (``vehicle.whill.COMMAND_HOLD_S``, 200 ms: the WHILL's own
        hold and the keys' staleness budget): ``vehicle.whill.live_command``, the mock WHILL's rule too."""
        return live_command(inp.latest, inp.status, self.hold_s)

    # -- step --------------------------------------------------------------------------------------------------
    def react(self, inp: Inputs, now_ns: int, st: LinkStatus, chunks: list[Chunk]) -> Reaction:
        writes: list[bytes] = []
        self._startup(now_ns, self.check_link(st, now_ns), writes)

        steering, throttle, source = self.choose(inp)
        if not inp.tick and self._last_drive_write_ns is not None and \
                now_ns - self._last_drive_write_ns < int(self.WAKE_WRITE_GAP_S * NS):
            self.counters["tx.wake_skipped"] += 1  # the next wake or tick writes the newest command
        else:
            self._last_drive_write_ns = now_ns
            if source == "none" and self.idle == "release":
                writes.append(self.codec.joystick(0, 0, user_control=True))  # the chair's own joystick drives
                self.counters["tx.release"] += 1
            else:
                writes.append(self.mapping.encode(self.codec, steering, throttle))
                self.counters[f"tx.{self.mapping.mode}"] += 1
        front, side = self.mapping.values(steering, throttle)
        # What the WHILL applies is the clamped command (the mapping clamps and rounds).
        applied_st = max(-1.0, min(1.0, steering))
        applied_th = max(0.0, min(1.0, throttle))
        if source == "none":
            applied_st = applied_th = 0.0
        self.applied = (applied_st, applied_th, source)

        outs: list[Out] = []
        for ch in chunks:
            for fr in self.parser.feed(ch.data):
                self.frame_seen(ch.mono_ns)  # a checksum-valid frame of any kind: the WHILL at the right baud
                outs.extend(self._frame(fr, ch.mono_ns, ch.wall_ns))
        self.counters.update({f"parse.{k}": v for k, v in self.parser.counters().items()})

        if self.link_reason:
            if self._last_start_ns is None or now_ns - self._last_start_ns >= self.restart_every_ns:
                if st.connected and self._init_due is None:
                    self._send_start(now_ns, writes)
            if not outs and inp.tick:  # "no chair" once per cycle, not again on every command's arrival
                outs.append(self._state(None, None, valid=False))
            self.note = f"{self.link_reason}; sending joystick {front}/{side} ({source})"
        else:
            d = self.last
            err = f", WHILL error {d.error_code}" if d is not None and d.error_code else ""
            power = "" if d is None or d.power_on else ", WHILL powered off"
            self.note = f"{self.model} ok, {source} -> {self.mapping.mode} {front}/{side}{power}{err}"
            if d is not None and d.error_code:
                self._degraded = True
        return Reaction(outs, writes)

    def _frame(self, fr: W.Frame, mono_ns: int, wall_ns: int) -> list[Out]:
        kind = fr.kind
        if kind == W.DATASET1:
            try:
                d = self.codec.decode(fr.payload)
            except (ValueError, IndexError) as e:
                self.counters["rx.bad_dataset1"] += 1
                log.debug("bad dataset 1: %s", e)
                return []
            self.counters["rx.dataset1"] += 1
            if self.last is not None and self.last.error_code != d.error_code:
                log.warning("WHILL error code %d -> %d", self.last.error_code, d.error_code)
            self.last = d
            sp = self.speeds.update(d, mono_ns)
            return [self._state(d, sp, valid=sp is not None, stamp_ns=wall_ns)]
        if kind == W.RESP_POWER_ON:
            self.counters["rx.power_on_ack"] += 1
        elif kind == W.DATASET0:
            self.counters["rx.dataset0"] += 1
        else:
            self.counters["rx.other"] += 1
        return []

    def _state(self, d: W.Dataset1 | None, sp: tuple[float, float] | None, *, valid: bool,
               stamp_ns: int | None = None) -> Out:
        left, right = sp if sp is not None else (0.0, 0.0)
        st, th, src = self.applied
        fields = {"left_radps": float(left) + 0.0, "right_radps": float(right) + 0.0, "applied_steering": st,
                  "applied_throttle": th, "applied_source": src,
                  "power_on": bool(d.power_on) if d is not None else False,
                  "error_code": int(d.error_code) if d is not None else 0}
        if d is not None:
            fields["battery_pct"] = float(min(100, d.battery_pct))
            fields["speed_mode"] = int(d.speed_mode)
        return Out("whill.state", fields, valid=valid, stamp_ns=stamp_ns)


def add_args(p: argparse.ArgumentParser) -> None:
    add_port_args(p, default_port="/dev/ttyUSB0", default_baud=W.BAUD,
                  baud_help=f"baud rate (default {W.BAUD}; the WHILL only speaks 38400 8N2)")
    g = p.add_argument_group("WHILL")
    g.add_argument("--model", choices=("cr", "cr2"), default="cr2",
                   help="time-counter rule: cr = ms 0-200, cr2 = 10 ms units 0-255 (default cr2)")
    g.add_argument("--interval-ms", type=int, default=50, help="dataset-1 interval in ms (default 50; keep <= 100)")
    g.add_argument("--command", choices=("joystick", "velocity"), default="joystick",
                   help="SetJoystick (default) or SetVelocity (CR2 firmware)")
    g.add_argument("--steering", choices=("curvature", "joystick"), default="curvature",
                   help="steering sets the path curvature as on the mock WHILL (default), or the joystick's side "
                        "axis directly (turns on the spot)")
    g.add_argument("--fwd-kmh", type=float, default=6.0,
                   help="forward limit of the chair's speed mode, km/h (default 6; velocity mode: speed at "
                        "throttle 1)")
    g.add_argument("--turn-kmh", type=float, default=3.5,
                   help="turning limit of the chair's speed mode, km/h of wheel speed (default 3.5)")
    g.add_argument("--power-on", choices=("at-start", "always", "never"), default="at-start",
                   help="send SetPower(on) at the first open (default), after every re-open too, or never")
    g.add_argument("--idle", choices=("stop", "release"), default="stop",
                   help="no live command: hold the chair stopped (default) or hand it back to its own joystick")
    g.add_argument("--codec", choices=("auto", "sdk", "own"), default="auto",
                   help="build command frames with the official `whill` SDK (auto: when installed) or our own")


def build(args: argparse.Namespace) -> WhillCore:
    bauds = parse_baud(args.baud)
    if not 10 <= args.interval_ms <= 1000:
        raise ValueError(f"--interval-ms {args.interval_ms}: expected 10-1000")
    codec = W.make_codec(args.codec)
    link = SerialLink(args.port, bauds[0], bytesize=8, parity="N", stopbits=2,
                      reopen_after_s=args.reopen_after_s or None, name="whill").start()
    core = WhillCore(link, model=args.model, interval_ms=args.interval_ms, codec=codec,
                     mapping=W.DriveMapping(args.command, args.steering, args.fwd_kmh, args.turn_kmh),
                     power_on=args.power_on,
                     silent_s=args.silent_s, idle=args.idle)
    log.info("WHILL %s on %s (38400 8N2), codec %s, %s commands, data every %d ms", args.model, args.port,
             codec.name, args.command, args.interval_ms)

    def last_stop() -> None:
        try:
            link.write(core.mapping.encode(core.codec, 0.0, 0.0))
        finally:
            link.close()

    atexit.register(last_stop)
    return core


def main(argv: list[str] | None = None) -> int:
    return node_main("whill", build, argv, add_args)


if __name__ == "__main__":
    raise SystemExit(main())
