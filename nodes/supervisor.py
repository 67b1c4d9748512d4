"""The launcher: starts the router and every process of a declarative process list, and keeps them running.

The process list (``deploy/processes.toml``) says, per process: its name, its command, which device it stands
for and the commands for the ``mock`` and the ``real`` variant (and a ``replay`` template with a ``{recording}``
placeholder), its restart policy, and whether the others wait for its ``READY`` line. The supervisor

* writes every process's output to ``<run dir>/<name>.log`` and its own to ``supervisor.log``;
* starts each process in its own process group with a parent-death signal, so neither Ctrl-C races nor a
  killed supervisor leave orphans;
* runs a ``oneshot`` step (a preparation, e.g. exporting the simulated town's routes) to its end before starting the
  next process: it must exit 0 within its ``ready_timeout_s`` or the start stops with its last line; it is never
  restarted, has no standby and is no dead node once done;
* restarts a process that exits (per policy) with exponential back-off, reset after a stable period; for a
  process with ``standby = true`` it keeps a warm copy loaded and waiting (``bus/standby.py``) and promotes
  it the moment the running one dies, so that the vehicle does not stand while a model or SciPy loads;
* stops the run (non-zero exit, with the process's last error line) when a process of the list keeps dying before
  it comes up (``nodes/start_failures.py``), instead of restarting it forever;
* answers control requests (``deepipc swap``): list, start a declared variant of a device, stop a process; a
  request is checked by ``nodes/launch_request.py`` and never carries a command;
* keeps an emulated device's emulator (``[process.emulate]``) and its bridge together: an emulator lives and dies
  with the bridge that reads it. A bridge of the ``emulate`` variant started on request gets a fresh emulator
  first (``<bridge>_emu``) and starts once its emulator is READY; retiring a bridge retires its emulator, so a
  swap back to the mock leaves one plant. In a launch that emulates a device, its ``real`` is its emulated device;
* on SIGINT/SIGTERM (or at the end of ``--duration``) stops everything: SIGTERM to each group in reverse start
  order, SIGKILL after a grace period; then prints a one-screen summary (processes, restarts, exit codes, key
  rates measured on the bus against the key table, node states from their heartbeats).
"""

from __future__ import annotations

import ctypes
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from nodes.launch_request import RequestRefused, StartVariant, StopProcess, check_request
from bus.acl import emulator_process, emulator_role
from bus.security import IDENTITY_ENV
from bus.standby import PROMOTE, STANDBY_ENV, STANDBY_LINE
from nodes.start_failures import StartFailures

RESTART_POLICIES = ("always", "on-failure", "never")
VARIANTS = ("mock", "real", "replay")  # what a device may declare; replay is a template started on request
EMULATE = "emulate"  # a launch-time variant: the device's emulator on a pty and the real bridge reading it
RECORDING = "{recording}"  # the replay template's placeholder for the recording's path (one whole argument)
_VAR = re.compile(r"{(\w+)}")
# A log line at ERROR or CRITICAL (the nodes' format: "<time> <name> ERROR <message>"): the best "last error".
_ERROR_LINE = re.compile(r"\b(ERROR|CRITICAL)\b")


class ProcessListError(ValueError):
    """The process list is missing, malformed or asks for something that does not exist."""


@dataclass
class ProcessSpec:
    name: str
    command: list[str]
    device: str | None = None  # the device this process stands for (camera, gnss, imu, whill), if any
    variant: str | None = None  # "mock", "real" or "emulate" for a device process
    restart: str = "on-failure"
    ready: bool = True  # wait for its READY line before starting the next process
    ready_timeout_s: float = 60.0
    env: dict[str, str] = field(default_factory=dict)
    keys: tuple[str, ...] = ()  # key-table names a device publishes (what a swap waits for)
    variants: dict[str, list[str]] = field(default_factory=dict)  # every variant's command, for swaps
    # Added to the process's niceness (0-19): what only watches (the monitor's pictures, the simulated humans)
    # yields the CPU to the driving path, so a restarted inference node is not starved on a small computer.
    nice: int = 0
    # Keep a warm standby (bus/standby.py): only for a command or a device's mock, never a real bridge, which
    # owns its port.
    standby: bool = False
    # A step that runs to its end before the next process starts (exit 0, within ready_timeout_s); it holds no bus
    # session, so it gets no identity in the secure mode.
    oneshot: bool = False
    # Why its real variant may not run in this launch (a device's real_needs unmet): refused at load time, and to a
    # swap (deepipc swap DEVICE --to real) later.
    real_refused: str | None = None
    # The device's emulator (its [process.emulate] table), for its emulate variant: what a bridge of that variant
    # reads, started as emulator_process(<the bridge's name>) before it.
    emulator_command: list[str] = field(default_factory=list)

    def restarts_after(self, rc: int | None) -> bool:
        """Whether its restart policy restarts it after an exit with ``rc``."""
        return not (self.restart == "never" or (self.restart == "on-failure" and rc == 0))


def _fill(cmd: list[str], variables: dict[str, str], where: str, keep: tuple[str, ...] = (),
          what: str = "its command") -> list[str]:
    """``{var}`` replaced in every argument; an unknown variable is an error unless it is in ``keep``."""
    def one(m: re.Match) -> str:
        if m.group(1) in variables:
            return variables[m.group(1)]
        if m.group(0) in keep:
            return m.group(0)
        if m.group(1) == "run_dir":
            raise ProcessListError(f"{where}: {{run_dir}} in {what} is the run folder, known only to a launch "
                                   f"(load_process_list(..., run_dir=...))")
        raise ProcessListError(f"{where}: unknown variable {m.group(0)} in {what}")

    return [_VAR.sub(one, c) for c in cmd]


def _emulated(table, where: str, variables: dict[str, str]) -> tuple[list[str], list[str]]:
    """(emulator, bridge) commands of a device's ``[process.emulate]`` table: the device on a pty (``emulators``),
    started as ``<name>_emu`` before its real bridge, which opens the emulator's link as its port."""
    if not isinstance(table, dict):
        raise ProcessListError(f"{where}: no [process.emulate] table (emulator and bridge commands) for this device")
    return (_fill(_command(table.get("emulator"), where, "the emulate.emulator command"), variables, where),
            _fill(_command(table.get("bridge"), where, "the emulate.bridge command"), variables, where))


def _command(v, where: str, what: str) -> list[str]:
    if not (isinstance(v, list) and v and all(isinstance(c, str) for c in v)):
        raise ProcessListError(f"{where}: {what} must be a non-empty list of strings")
    return v


def load_process_list(path: str | Path, *, devices: dict[str, str] | None = None,
                      variables: dict[str, str] | None = None, python: str | None = None,
                      only: set[str] | None = None, profile: str | None = None,
                      run_dir: str | Path | None = None, include: set[str] | None = None) -> list[ProcessSpec]:
    """Reads and checks a process list. ``devices`` picks mock/real per device (default: the file's
    ``default`` variant, mock); ``variables`` override ``[vars]`` used as ``{name}`` in commands; a process
    with ``profiles = [...]`` is started only when ``profile`` (who drives: deepipc, expert) is among them.
    ``{python}`` and ``{run_dir}`` (the run folder; without one, a list that uses it is refused) are filled in
    commands and in the values of ``[vars]``. A device's ``real_needs = {var = "what to give"}`` refuses its real
    variant while one of those variables still has the list's own value (the simulated world's, e.g. its route
    file). A process with ``optional = true`` is started only when ``include`` names it
    (``deploy/run_all.sh --view``)."""
    path = Path(path)
    if not path.is_file():
        raise ProcessListError(f"process list not found: {path}")
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ProcessListError(f"process list {path} is not valid TOML: {e}") from None
    defaults = {k: str(v) for k, v in doc.get("vars", {}).items()}
    variables_all = dict(defaults)
    for k, v in (variables or {}).items():
        if k not in variables_all:
            raise ProcessListError(f"--set {k}: no such variable in {path} (known: {', '.join(variables_all)})")
        variables_all[k] = str(v)
    builtins = {"python": python or sys.executable}
    if run_dir is not None:
        builtins["run_dir"] = str(run_dir)
    for k in builtins:
        if k in variables_all:
            raise ProcessListError(f"{path}: [vars] {k} is set by the launcher, not by the list")
    # A variable may be spelled with the launcher's own ({run_dir}/routes.geojson); not with another variable.
    variables_all = {k: _fill([v], builtins, f"{path}: [vars] {k}", what="its value")[0]
                     for k, v in variables_all.items()}
    defaults = {k: _fill([v], builtins, f"{path}: [vars] {k}", what="its value")[0] for k, v in defaults.items()}
    variables_all.update(builtins)
    devices = dict(devices or {})
    entries = doc.get("process")
    if not isinstance(entries, list) or not entries:
        raise ProcessListError(f"{path}: no [[process]] entries")
    seen_devices = set()
    out: list[ProcessSpec] = []
    all_profiles = sorted({p for e in entries if isinstance(e, dict) for p in e.get("profiles", [])})
    if profile is not None and profile not in all_profiles:
        raise ProcessListError(f"unknown driver/profile {profile!r} (the process list has: "
                               f"{', '.join(all_profiles) or 'none'})")
    for i, e in enumerate(entries):
        where = f"{path}: process #{i + 1}"
        if profile is not None and "profiles" in e and profile not in e["profiles"]:
            continue
        name = e.get("name")
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_\-]+", name):
            raise ProcessListError(f"{where}: 'name' missing or not a plain word")
        where = f"{path}: process {name!r}"
        if any(p.name == name for p in out):
            raise ProcessListError(f"{where}: duplicate name")
        oneshot = e.get("oneshot", False)
        if type(oneshot) is not bool:
            raise ProcessListError(f"{where}: oneshot must be true or false, got {oneshot!r}")
        # It runs once, to its end, before the next process: nothing that keeps a process alive applies.
        clash = [f for f in ("device", "standby", "restart", "ready") if oneshot and f in e]
        if clash:
            raise ProcessListError(f"{where}: a oneshot step takes no {', '.join(clash)} (it runs once, to its "
                                   f"end, before the next process starts)")
        optional = e.get("optional", False)
        if type(optional) is not bool:
            raise ProcessListError(f"{where}: optional must be true or false, got {optional!r}")
        if optional and name not in (include or set()):
            continue
        device = e.get("device")
        variant = None
        variants = {}
        emulator: list[str] = []
        real_refused = None
        if device is not None:
            seen_devices.add(device)
            for v in VARIANTS:
                if e.get(v) is not None:
                    variants[v] = _fill(_command(e[v], where, f"the {v!r} command"), variables_all, where,
                                        keep=(RECORDING,) if v == "replay" else ())
            if "replay" in variants and RECORDING not in variants["replay"]:
                raise ProcessListError(f"{where}: the 'replay' command needs a {RECORDING} argument")
            variant = devices.pop(device, e.get("default", "mock"))
            if variant not in ("mock", "real", EMULATE):
                raise ProcessListError(f"{where}: device variant must be mock, real or emulate, got {variant!r}")
            if e.get(EMULATE) is not None or variant == EMULATE:  # a swap may start it later too
                emulator, variants[EMULATE] = _emulated(e.get(EMULATE), where, variables_all)
            if variant == EMULATE:
                cmd = variants[EMULATE]
                out.append(ProcessSpec(emulator_process(name), emulator, None, None, "always", True, 60.0,
                                       {}, (), {}, int(e.get("nice", 0))))
            elif variant not in variants:
                raise ProcessListError(f"{where}: no {variant!r} command for device {device!r}")
            else:
                cmd = variants[variant]
            # an emulated device is the simulated world's: its defaults (the town's routes) are the right ones
            real_refused = _unmet_real_needs(e.get("real_needs", {}), defaults, variables_all, device, where)
            if variant == "real" and real_refused:
                raise ProcessListError(f"--device {real_refused}")
        else:
            cmd = _fill(_command(e.get("command"), where, "the command"), variables_all, where)
        restart = e.get("restart", "on-failure")
        if restart not in RESTART_POLICIES:
            raise ProcessListError(f"{where}: restart must be one of {', '.join(RESTART_POLICIES)}")
        env = {str(k): _VAR.sub(lambda m: variables_all.get(m.group(1), m.group(0)), str(v))
               for k, v in e.get("env", {}).items()}
        keys = e.get("keys", [])
        if not (isinstance(keys, list) and all(isinstance(k, str) for k in keys)):
            raise ProcessListError(f"{where}: keys must be a list of key-table names")
        from bus import keys as K

        for k in keys:
            if k not in K.BY_NAME:
                raise ProcessListError(f"{where}: unknown key {k!r} (see `deepipc keys`)")
        nice = e.get("nice", 0)
        if type(nice) is not int or not 0 <= nice <= 19:
            raise ProcessListError(f"{where}: nice must be an integer from 0 to 19, got {nice!r}")
        standby = e.get("standby", False)
        if type(standby) is not bool:
            raise ProcessListError(f"{where}: standby must be true or false, got {standby!r}")
        if oneshot:
            restart = "never"
        out.append(ProcessSpec(name, cmd, device, variant, restart, bool(e.get("ready", True)),
                               float(e.get("ready_timeout_s", 60.0)), env, tuple(keys), variants, nice,
                               standby=standby and variant in (None, "mock"), oneshot=oneshot,
                               real_refused=real_refused, emulator_command=emulator))
    if devices:
        raise ProcessListError(f"--device names unknown devices: {', '.join(devices)} "
                               f"(known: {', '.join(sorted(seen_devices))})")
    optional_names = {e.get("name") for e in entries if isinstance(e, dict) and e.get("optional") is True}
    if include and include - optional_names:
        raise ProcessListError(f"no optional process {', '.join(sorted(include - optional_names))} in {path} "
                               f"(optional: {', '.join(sorted(map(str, optional_names))) or 'none'})")
    if only:
        unknown = only - {p.name for p in out}
        if unknown:
            raise ProcessListError(f"--only names unknown processes: {', '.join(sorted(unknown))}")
        # The router and the oneshot steps (what the others need prepared) always run.
        out = [p for p in out if p.name in only or p.name == "router" or p.oneshot]
    return out


def _unmet_real_needs(needs, defaults: dict[str, str], values: dict[str, str], device: str,
                      where: str) -> str | None:
    """A device's ``real_needs = {var = "what to give"}``: variables whose list value is the simulated world's (the
    simulated town's route file is no route for a real GNSS) must be given for a run with its real variant. The
    reason its real variant may not run, or None."""
    if not (isinstance(needs, dict) and all(n in defaults and isinstance(w, str) for n, w in needs.items())):
        raise ProcessListError(f"{where}: real_needs must map [vars] names to what to give, got {needs!r}")
    for n, what in needs.items():
        if values[n] == defaults[n]:
            return f"{device}=real: {n} is still the simulated world's ({values[n]}); give --set {n}=... ({what})"
    return None


def _pdeathsig() -> None:
    """In the child: die with SIGTERM when the supervisor dies (Linux), whatever killed it."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _child_setup(nice: int):
    """The child's pre-exec step: the parent-death signal, then its niceness (raising it needs no privilege)."""
    def setup() -> None:
        _pdeathsig()
        if nice:
            os.nice(nice)

    return setup


# The first restart comes 0.1 s after a death (one poll of the main loop: a killed node is back driving within
# ~3 s, and waiting longer only adds to the time the vehicle stands), doubling to BACKOFF_MAX_S for one that keeps
# crashing.
BACKOFF_FIRST_S = 0.1
# A new standby is started this long after the last one was promoted (or after the start sequence): its loading
# would compete for the CPU with the promoted process's first seconds and with the rest of the pipeline's start.
STANDBY_DELAY_S = 5.0
STANDBY_MAX_FAILURES = 3  # standbys that die before their STANDBY line, in a row, before the launcher stops trying
# A standby loads at the lowest priority, so that its imports and model load take only what the driving pipeline
# leaves of the CPU (on 2 cores a standby loading at normal priority dropped the plan rate under its minimum); on
# promotion the launcher gives every thread of it the process's own priority back. Lowering a niceness needs
# CAP_SYS_NICE (root, or `AmbientCapabilities=CAP_SYS_NICE` in a systemd unit): a launcher without it starts its
# standbys at the process's own niceness instead and says so.
STANDBY_NICE = 19
_CAP_SYS_NICE = 23


def can_lower_niceness() -> bool:
    """True when this process may lower another's niceness (CAP_SYS_NICE in its effective set)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("CapEff:"):
                return bool(int(line.split()[1], 16) >> _CAP_SYS_NICE & 1)
    except (OSError, ValueError, IndexError):
        pass
    return False


def set_niceness(pid: int, nice: int) -> int:
    """Sets the niceness of every thread of ``pid`` (Linux keeps one per thread; a thread created meanwhile
    inherits it from its creator, hence two passes). Returns how many threads were set."""
    done: set[int] = set()
    for _ in range(2):
        try:
            tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        except OSError:
            tids = [pid]
        for tid in tids:
            if tid not in done:
                try:
                    os.setpriority(os.PRIO_PROCESS, tid, nice)
                    done.add(tid)
                except ProcessLookupError:
                    pass  # a thread that ended
    return len(done)


@dataclass
class Standby:
    """A warm copy of a process: started, built, waiting on its stdin to be promoted."""
    popen: subprocess.Popen
    started_mono: float
    ready: threading.Event = field(default_factory=threading.Event)  # its STANDBY line was seen
    reader: threading.Thread | None = None
    last_lines: list[str] = field(default_factory=list)
    ready_logged: bool = False


@dataclass
class Proc:
    spec: ProcessSpec
    popen: subprocess.Popen | None = None
    started_mono: float = 0.0
    restarts: int = 0
    backoff_s: float = BACKOFF_FIRST_S
    next_start: float | None = None
    last_rc: int | None = None
    ready: threading.Event = field(default_factory=threading.Event)
    reader: threading.Thread | None = None
    last_lines: list[str] = field(default_factory=list)
    last_error: str | None = None  # its last ERROR/CRITICAL line since it was last started
    gave_up: bool = False
    retiring_since: float | None = None  # asked to stop for good (a swap replaced it)
    declared: bool = True  # from the process list (False: started on request, e.g. by a swap)
    standby: Standby | None = None
    standby_next: float | None = None  # when to start the next standby (None: not scheduled)
    standby_failures: int = 0  # standbys in a row that died before their STANDBY line
    waits_for: str | None = None  # started once this process (its emulator) is READY; None: not waiting

    def last_error_line(self) -> str | None:
        return self.last_error or next((ln for ln in reversed(self.last_lines) if ln.strip()), None)


class Supervisor:
    BACKOFF_MAX_S = 10.0
    STABLE_S = 30.0  # a process that ran this long gets its back-off reset
    STOP_GRACE_S = 5.0

    def __init__(self, specs: list[ProcessSpec], run_dir: Path, env: dict[str, str] | None = None, out=sys.stdout,
                 start_failures: StartFailures | None = None):
        self.specs = specs
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.procs = {s.name: Proc(s) for s in specs}
        self.stop_event = threading.Event()
        self.out = out
        self._log = open(self.run_dir / "supervisor.log", "a", buffering=1)
        self.lock = threading.RLock()  # poll() and control requests (from the bus) change self.procs
        self.python = sys.executable
        self.t0 = time.monotonic()
        self.start_failures = start_failures or StartFailures()
        self.failure: str | None = None  # why the run was stopped (a process that cannot start); None: it was not
        # variant -> why a start request may not run it in this launch (a real bridge on an unauthenticated bus),
        # checked after the request itself, so an undeclared variant still gets the list's refusal
        self.refused_variants: dict[str, str] = {}
        self.own_nice = os.getpriority(os.PRIO_PROCESS, 0)
        self.low_priority_standbys = can_lower_niceness()
        if any(s.standby for s in specs) and not self.low_priority_standbys:
            self.log("standbys load at their process's own priority: this launcher lacks CAP_SYS_NICE to give a "
                     "promoted one its priority back (run it as root or grant it the capability)")
        (self.run_dir / "processes.json").write_text(json.dumps(
            [{"name": s.name, "command": s.command, "device": s.device, "variant": s.variant,
              "restart": s.restart, "standby": s.standby, "oneshot": s.oneshot} for s in specs], indent=1))

    def log(self, msg: str) -> None:
        line = f"{time.strftime('%H:%M:%S')} supervisor {msg}"
        self._log.write(line + "\n")
        print(line, file=self.out, flush=True)

    # -- one process -------------------------------------------------------------------------------------------
    def _start(self, p: Proc) -> None:
        s = p.spec
        logf = open(self.run_dir / f"{s.name}.log", "ab", buffering=0)
        logf.write(f"--- start {time.strftime('%Y-%m-%d %H:%M:%S')}: {' '.join(s.command)}\n".encode())
        p.ready.clear()
        p.last_lines, p.last_error = [], None
        p.started_mono = time.monotonic()
        try:
            p.popen = self._spawn(s)
        except OSError as e:
            logf.write(f"--- cannot start: {e}\n".encode())
            logf.close()
            self.log(f"{s.name}: cannot start {s.command[0]!r}: {e}")
            p.popen = None
            p.last_error = f"cannot start {s.command[0]!r}: {e}"
            self._exited(p, 127, came_up=False)
            return
        p.next_start = None
        p.reader = threading.Thread(target=self._pump, args=(p, p.popen, logf), daemon=True)
        p.reader.start()
        self.log(f"{s.name}: started pid {p.popen.pid}"
                 + (f" ({s.device}: {s.variant})" if s.device else "") + (f", restart #{p.restarts}" if p.restarts else ""))

    def _spawn(self, s: ProcessSpec, standby: bool = False) -> subprocess.Popen:
        env = {**self.env, **s.env}
        env.pop(STANDBY_ENV, None)
        if standby:
            env[STANDBY_ENV] = "1"
        nice = max(s.nice, STANDBY_NICE) if standby and self.low_priority_standbys else s.nice
        return subprocess.Popen(s.command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                stdin=subprocess.PIPE if standby else subprocess.DEVNULL, env=env,
                                start_new_session=True, preexec_fn=_child_setup(nice))

    def _pump(self, p: Proc, popen: subprocess.Popen, logf) -> None:
        """Copies the child's output to its log; notices its READY line (and a standby's STANDBY line). A
        standby's lines are its own until it is promoted, then they are the process's."""
        with logf:
            for raw in iter(popen.stdout.readline, b""):
                line = raw.decode(errors="replace").rstrip()
                if p.popen is not popen:
                    # A standby (loading, waiting, or stopped without having run): the log is the process's, so
                    # its lines are marked as the standby's.
                    logf.write(b"[standby %d] " % popen.pid + raw)
                    sb = p.standby
                    if sb is not None and sb.popen is popen:
                        if line.startswith(STANDBY_LINE):
                            sb.ready.set()
                        sb.last_lines = (sb.last_lines + [line])[-5:]
                    continue
                logf.write(raw)
                if line.startswith("READY"):
                    p.ready.set()
                if _ERROR_LINE.search(line):
                    p.last_error = line
                p.last_lines = (p.last_lines + [line])[-5:]
            popen.stdout.close()

    # -- the warm standby (bus/standby.py) ---------------------------------------------------------------------
    def _start_standby(self, p: Proc) -> None:
        s = p.spec
        p.standby_next = None
        logf = open(self.run_dir / f"{s.name}.log", "ab", buffering=0)
        logf.write(f"--- standby {time.strftime('%Y-%m-%d %H:%M:%S')}: {' '.join(s.command)}\n".encode())
        try:
            popen = self._spawn(s, standby=True)
        except OSError as e:
            logf.close()
            self.log(f"{s.name}: cannot start its standby: {e}")
            self._standby_failed(p)
            return
        sb = p.standby = Standby(popen, time.monotonic())
        sb.reader = threading.Thread(target=self._pump, args=(p, popen, logf), daemon=True)
        sb.reader.start()
        self.log(f"{s.name}: standby started, pid {popen.pid}")

    def _standby_failed(self, p: Proc) -> None:
        p.standby_failures += 1
        if p.standby_failures >= STANDBY_MAX_FAILURES:
            self.log(f"{p.spec.name}: its standby died {p.standby_failures} times before it was ready; no more "
                     f"standbys (a death restarts it cold)")
            return
        p.standby_next = time.monotonic() + STANDBY_DELAY_S

    def _poll_standby(self, p: Proc, now: float) -> None:
        sb = p.standby
        if sb is not None and sb.popen.poll() is not None:
            if sb.reader is not None:
                sb.reader.join(timeout=1)
            p.standby = None
            was_ready = sb.ready.is_set()
            tail = " | ".join(sb.last_lines[-2:])
            self.log(f"{p.spec.name}: its standby died (exit {sb.popen.returncode})"
                     + ("" if was_ready else " before it was ready") + (f"; last output: {tail}" if tail else ""))
            if was_ready:
                p.standby_failures = 0
                p.standby_next = now + STANDBY_DELAY_S
            else:
                self._standby_failed(p)
        elif sb is not None and not sb.ready.is_set() and now - sb.started_mono > 2 * p.spec.ready_timeout_s:
            # Loading at the lowest priority takes longer than a start, but one that never gets ready must not
            # hold back the others' (they load one at a time): its death is counted as a failed standby.
            self.log(f"{p.spec.name}: its standby is not ready after {now - sb.started_mono:.0f} s; killing it")
            _signal_group(sb.popen, signal.SIGKILL)
        elif sb is not None and sb.ready.is_set() and not sb.ready_logged:
            sb.ready_logged = True
            self.log(f"{p.spec.name}: standby ready after {now - sb.started_mono:.1f} s")
        elif sb is None and p.standby_next is not None and now >= p.standby_next and p.popen is not None \
                and p.retiring_since is None and not p.gave_up and not self.stop_event.is_set() \
                and not self._standby_loading():
            self._start_standby(p)

    def _standby_loading(self) -> bool:
        """True while a standby is loading: they load one at a time, so that however the CPU is shared (all of
        them due at once after the start sequence; no CAP_SYS_NICE for the low priority) the pipeline keeps
        all but one core's worth of it."""
        return any(q.standby is not None and not q.standby.ready.is_set() for q in self.procs.values())

    def _promote(self, p: Proc) -> bool:
        """Makes ``p``'s ready standby its running process. False (and nothing changed) when it cannot."""
        sb = p.standby
        if sb is None or not sb.ready.is_set() or sb.popen.poll() is not None:
            return False
        p.ready.clear()
        p.last_lines, p.last_error = [], None
        prev = (p.popen, p.reader, p.started_mono)
        # The process's own before the pipe is written, so that its READY line is noticed as the process's.
        p.popen, p.reader, p.started_mono, p.standby = sb.popen, sb.reader, time.monotonic(), None
        if self.low_priority_standbys and p.spec.nice < STANDBY_NICE:
            try:
                set_niceness(sb.popen.pid, min(19, self.own_nice + p.spec.nice))
            except OSError as e:  # it runs on at the standby's priority: slow, but it runs
                self.log(f"{p.spec.name}: cannot give the promoted standby its priority back: {e}")
        try:
            sb.popen.stdin.write(PROMOTE)
            sb.popen.stdin.flush()
        except (BrokenPipeError, OSError) as e:
            p.popen, p.reader, p.started_mono = prev
            p.standby = sb
            self.log(f"{p.spec.name}: its standby cannot be promoted ({e})")
            return False
        p.next_start = None
        p.restarts += 1
        p.standby_next = time.monotonic() + STANDBY_DELAY_S
        self.log(f"{p.spec.name}: started pid {sb.popen.pid} (its standby, promoted), restart #{p.restarts}")
        return True

    def _schedule_restart(self, p: Proc) -> None:
        s = p.spec
        rc = p.last_rc
        if not s.restarts_after(rc):
            p.gave_up = True
            self.log(f"{s.name}: exited with {rc}; not restarting (policy {s.restart})")
            return
        if p.started_mono and time.monotonic() - p.started_mono > self.STABLE_S:
            p.backoff_s = BACKOFF_FIRST_S
        p.next_start = time.monotonic() + p.backoff_s
        self.log(f"{s.name}: exited with {rc}; restarting in {p.backoff_s:.1f} s")
        p.backoff_s = min(self.BACKOFF_MAX_S, p.backoff_s * 2)

    def _exited(self, p: Proc, rc: int, came_up: bool) -> None:
        """After an exit (or a failed exec): restart per policy, unless it keeps failing to start."""
        s = p.spec
        p.last_rc = rc
        if s.oneshot:  # one that could not even be started (exec failed)
            self._oneshot_ended(p)
            return
        will_restart = s.restarts_after(rc)
        n = self.start_failures.exited(s.name, came_up)
        if will_restart and n and self.start_failures.exhausted(s.name):
            reason = self.start_failures.reason(s.name, n, p.last_error_line())
            p.gave_up, p.next_start = True, None
            if p.declared:
                self.fail(reason)
            else:  # started on request (a swap): only that one goes; the run and the old driver go on
                self.log(f"{reason}; giving up on it")
            return
        self._schedule_restart(p)

    def fail(self, reason: str) -> None:
        """Stops the run: the launcher exits non-zero with ``reason``."""
        if self.failure is None:
            self.failure = reason
            self.log(f"stopping the run: {reason}")
        self.stop_event.set()

    def _came_up(self, p: Proc) -> bool:
        return p.ready.is_set() or time.monotonic() - p.started_mono >= self.STABLE_S

    # -- the whole set -----------------------------------------------------------------------------------------
    def start_all(self) -> None:
        for p in self.procs.values():
            if self.stop_event.is_set():
                return
            self._start(p)
            if p.spec.oneshot:
                self._wait_done(p)
            elif p.spec.ready:
                self._wait_up(p)
        # The standbys load once the list is up, so they do not slow its start.
        for p in self.procs.values():
            if p.spec.standby:
                p.standby_next = time.monotonic()

    def _wait_done(self, p: Proc) -> None:
        """Waits for the oneshot ``p`` to end (``poll`` notices it and judges its exit), killing it after
        ``ready_timeout_s``: what comes next needs what it prepares."""
        while not self.stop_event.is_set() and p.popen is not None:
            if time.monotonic() - p.started_mono > p.spec.ready_timeout_s:
                _signal_group(p.popen, signal.SIGKILL)
                p.popen.wait()
                if p.reader is not None:
                    p.reader.join(timeout=1)  # its last lines first: the reason below is the one reported
                p.last_error = f"did not finish within {p.spec.ready_timeout_s:g} s"
            self.poll()
            self.stop_event.wait(0.05)

    def _oneshot_ended(self, p: Proc) -> None:
        """A oneshot's exit: done when 0 (never restarted); otherwise the start stops with its last line."""
        p.gave_up = True  # never restarted, whatever its exit
        took = time.monotonic() - p.started_mono
        if p.last_rc == 0:
            self.log(f"{p.spec.name}: done in {took:.1f} s")
            return
        last = p.last_error_line()
        self.fail(f"{p.spec.name} (a oneshot step) failed with exit {p.last_rc}"
                  + (f"; last line: {last}" if last else "; it printed nothing")
                  + f" (see {self.run_dir / (p.spec.name + '.log')})")

    def _wait_up(self, p: Proc) -> None:
        """Waits for ``p``'s READY line (through restarts: one that dies before it is noticed by ``poll``, which
        restarts it or stops the run), or until it runs ``ready_timeout_s`` without one."""
        while not self.stop_event.is_set():
            if p.ready.is_set():
                self.log(f"{p.spec.name}: ready after {time.monotonic() - p.started_mono:.1f} s")
                return
            if p.gave_up:
                return  # exited and not restarted (its policy); already logged
            alive = p.popen is not None and p.popen.poll() is None
            if alive and time.monotonic() - p.started_mono > p.spec.ready_timeout_s:
                self.log(f"{p.spec.name}: running but not ready within {p.spec.ready_timeout_s:g} s "
                         f"(see {self.run_dir / (p.spec.name + '.log')}); going on")
                return
            self.poll()
            self.stop_event.wait(0.05)

    def poll(self) -> None:
        """Notices exits and performs due restarts (called from the main loop)."""
        with self.lock:
            self._poll()

    def _poll(self) -> None:
        now = time.monotonic()
        for p in list(self.procs.values()):
            if p.retiring_since is not None:
                if p.popen is not None and p.popen.poll() is None:
                    if now - p.retiring_since > self.STOP_GRACE_S:
                        self.log(f"{p.spec.name}: did not stop within {self.STOP_GRACE_S:g} s; killing")
                        _signal_group(p.popen, signal.SIGKILL)
                    continue
                if p.popen is not None:
                    p.last_rc = p.popen.returncode
                    _signal_group(p.popen, signal.SIGKILL)
                    p.popen = None
                    self.log(f"{p.spec.name}: stopped (exit {p.last_rc})")
                continue
            if p.popen is not None and p.popen.poll() is not None:
                p.last_rc = p.popen.returncode
                if p.reader is not None:
                    p.reader.join(timeout=1)
                p.popen = None
                if p.spec.oneshot:
                    self._oneshot_ended(p)
                    continue
                came_up = self._came_up(p)
                tail = " | ".join(p.last_lines[-2:])
                self.log(f"{p.spec.name}: died (exit {p.last_rc})" + ("" if came_up else " before its READY line")
                         + (f"; last output: {tail}" if tail else ""))
                # One that was up and would be restarted hands over to its warm standby; one that died before its
                # READY line gets the cold restart that counts it as a start failure.
                if not (came_up and p.spec.restarts_after(p.last_rc) and self._promote(p)):
                    self._exited(p, p.last_rc, came_up)
            elif p.popen is None and p.next_start is not None and now >= p.next_start and not p.gave_up:
                p.restarts += 1
                self._start(p)
            elif p.popen is None and p.waits_for is not None and not p.gave_up:
                self._start_when_up(p)
            if p.spec.standby:
                self._poll_standby(p, now)

    # -- control (deepipc swap, through the launcher's queryable) ---------------------------------------------------
    def _state(self, p: Proc) -> str:
        alive = p.popen is not None and p.popen.poll() is None
        if p.retiring_since is not None:
            return "stopping" if alive else "stopped"
        if alive:
            return "running" if self._came_up(p) else "starting"
        if p.waits_for is not None and not p.gave_up:
            return "starting"  # a bridge waiting for its emulator
        if p.next_start is not None:
            return "restarting"
        if p.spec.oneshot and p.last_rc == 0:
            return "done"  # a step that did its work, not a process that went away
        return "exited" if p.last_rc == 0 else "failed"

    def process_table(self) -> list[dict]:
        """What a control request may learn: names, variants, states and PIDs (never command lines)."""
        return [{"name": p.spec.name, "device": p.spec.device, "variant": p.spec.variant, "state": self._state(p),
                 "pid": p.popen.pid if p.popen is not None else None, "restarts": p.restarts,
                 "keys": list(p.spec.keys),
                 "standby": None if p.standby is None else ("ready" if p.standby.ready.is_set() else "loading")}
                for p in self.procs.values()]

    def declared_variants(self) -> dict[str, tuple[str, ...]]:
        """device -> the variants the process list declares for it (what a start request may name)."""
        out: dict[str, tuple[str, ...]] = {}
        for p in self.procs.values():
            if p.spec.device and p.declared:
                declared = [v for v in VARIANTS + (EMULATE,) if v in p.spec.variants]
                if p.spec.variant == EMULATE and "real" not in declared:
                    declared.append("real")  # this launch's real device is its emulator
                out.setdefault(p.spec.device, tuple(declared))
        return out

    def control(self, req: dict) -> dict:
        """One launcher request (already decoded): list, start a declared variant of a device, or stop a process
        for good. A refused request gets the reason; nothing in it is ever run."""
        with self.lock:
            self._poll()  # exits noticed first, so that the states in the reply are current
            try:
                action = check_request(req, variants=self.declared_variants(), processes=tuple(self.procs))
                if isinstance(action, StartVariant) and action.variant in self.refused_variants:
                    raise RequestRefused(self.refused_variants[action.variant])
                if isinstance(action, StartVariant):
                    name = self._start_variant(action)
                    return {"ok": True, "error": "", "name": name, "processes": self.process_table()}
                if isinstance(action, StopProcess):
                    self._retire(action.name)
                return {"ok": True, "error": "", "processes": self.process_table()}
            except (RequestRefused, ProcessListError) as e:
                self.log(f"control request refused: {e}")
                return {"ok": False, "error": str(e), "processes": self.process_table()}

    def _start_variant(self, a: StartVariant) -> str:
        base = next(p.spec for p in self.procs.values() if p.spec.device == a.device and p.declared)
        variant = a.variant
        if variant == "real" and base.variant == EMULATE:
            variant = EMULATE  # the launch emulates this device: the real bridge reads an emulator again
        if variant == "real" and base.real_refused:
            raise RequestRefused(f"{base.real_refused} when launching")
        # A slot holds its driver and at most one replacement being swapped in: repeated requests cannot pile up
        # processes.
        live = [p.spec.name for p in self.procs.values()
                if p.spec.device == a.device and self._state(p) in ("running", "starting", "restarting")]
        if len(live) >= 2:
            raise ProcessListError(f"device {a.device!r} already has {', '.join(live)}: a swap is under way; "
                                   f"stop one first")
        if variant == "replay":
            # The list's template; the checked recording path fills its {recording} argument, as one argument.
            cmd = [a.recording if c == RECORDING else c for c in base.variants["replay"]]
        else:
            cmd = list(base.variants[variant])
        n = 2
        while f"{a.device}-{a.variant}-{n}" in self.procs:
            n += 1
        name = f"{a.device}-{a.variant}-{n}"
        # A driver of the process list is a node: it takes --name (its liveliness and status show the new name).
        if variant != "replay":
            cmd += ["--name", name]
        spec = ProcessSpec(name, cmd, a.device, variant, base.restart, False, base.ready_timeout_s,
                           dict(base.env), base.keys, base.variants, base.nice,  # no standby: a swap's stand-in
                           emulator_command=base.emulator_command)
        p = Proc(spec, declared=False)
        what = f"{a.device}: {variant}" + (f", recording {a.recording}" if a.recording else "")
        if variant == EMULATE:
            # Its own emulator first; the bridge opens the emulator's link once the emulator is READY (poll).
            emu = self._start_emulator(spec)
            p.waits_for = emu.spec.name
            self.procs[name] = p
            self.log(f"{name}: to start on request ({what}) once {emu.spec.name} is ready")
            return name
        self.procs[name] = p
        self._start(p)
        if p.popen is None:
            raise ProcessListError(f"cannot start {cmd[0]!r} for {name}")
        self.log(f"{name}: started on request ({what})")
        return name

    def _start_emulator(self, bridge: ProcessSpec) -> Proc:
        """Starts the emulator the bridge ``bridge`` will read, as ``emulator_process(bridge.name)``, with the
        emulator's identity (its role: ``bus.acl.emulator_role`` of the bridge's) in the secure mode."""
        env = dict(bridge.env)
        if env.get(IDENTITY_ENV):
            env[IDENTITY_ENV] = emulator_role(env[IDENTITY_ENV])
        spec = ProcessSpec(emulator_process(bridge.name), list(bridge.emulator_command), None, None, "always", True,
                           bridge.ready_timeout_s, env, (), {}, bridge.nice)
        emu = Proc(spec, declared=False)
        self.procs[spec.name] = emu
        self._start(emu)
        if emu.popen is None:
            del self.procs[spec.name]
            raise ProcessListError(f"cannot start {spec.command[0]!r} for {spec.name}")
        self.log(f"{spec.name}: started on request (the emulator {bridge.name} reads)")
        return emu

    def _start_when_up(self, p: Proc) -> None:
        """Starts the bridge ``p`` once its emulator is READY; gives up on it when the emulator is given up on."""
        emu = self.procs.get(p.waits_for)
        if emu is None or emu.gave_up or emu.retiring_since is not None:
            p.waits_for, p.gave_up, p.last_rc = None, True, None
            p.last_error = f"its emulator {emulator_process(p.spec.name)} could not start"
            self.log(f"{p.spec.name}: not started: its emulator did not come up")
        elif emu.ready.is_set():
            p.waits_for = None
            self._start(p)
            self.log(f"{p.spec.name}: started on request (its emulator is ready)")
        elif time.monotonic() - emu.started_mono > emu.spec.ready_timeout_s:
            p.waits_for = None
            self.log(f"{emu.spec.name}: running but not ready within {emu.spec.ready_timeout_s:g} s; starting "
                     f"{p.spec.name} anyway")
            self._start(p)

    def _retire(self, name: str) -> None:
        p = self.procs.get(name)
        if p is None:
            raise ProcessListError(f"no process {name!r}")
        if p.spec.name == "router":
            raise ProcessListError("the router cannot be stopped through itself")
        p.gave_up = True
        p.next_start = None
        p.waits_for = None
        p.retiring_since = time.monotonic()
        if p.popen is not None and p.popen.poll() is None:
            _signal_group(p.popen, signal.SIGTERM)
        self._drop_standbys([p])
        self.log(f"{name}: stopping for good (requested)")
        emu = self.procs.get(emulator_process(name)) if p.spec.variant == EMULATE else None
        if emu is not None and emu.retiring_since is None:
            # An emulator lives and dies with its bridge: left running, the WHILL's would be a second plant.
            self.log(f"{emu.spec.name}: stopping with {name}, the bridge that reads it")
            self._retire(emu.spec.name)

    def _drop_standbys(self, procs: list[Proc]) -> None:
        """Ends the standbys of ``procs`` (SIGTERM: each exits 0 without having run; SIGKILL after the grace
        period, shared by all) and schedules no others."""
        ending = []
        for p in procs:
            p.standby_next = None
            sb, p.standby = p.standby, None
            if sb is not None and sb.popen.poll() is None:
                _signal_group(sb.popen, signal.SIGTERM)
                ending.append(sb.popen)
        t_end = time.monotonic() + self.STOP_GRACE_S
        for popen in ending:
            try:
                popen.wait(max(0.0, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                _signal_group(popen, signal.SIGKILL)
                popen.wait()

    def stop_all(self) -> None:
        self.stop_event.set()
        with self.lock:
            self._drop_standbys(list(self.procs.values()))
        running = [p for p in reversed(list(self.procs.values())) if p.popen is not None and p.popen.poll() is None]
        # Nodes first, then the router last, so nodes can publish their last status.
        nodes = [p for p in running if p.spec.name != "router"]
        routers = [p for p in running if p.spec.name == "router"]
        for group in (nodes, routers):
            for p in group:
                _signal_group(p.popen, signal.SIGTERM)
            t_end = time.monotonic() + self.STOP_GRACE_S
            for p in group:
                try:
                    p.popen.wait(max(0.0, t_end - time.monotonic()))
                except subprocess.TimeoutExpired:
                    self.log(f"{p.spec.name}: did not stop within {self.STOP_GRACE_S:g} s; killing")
                    _signal_group(p.popen, signal.SIGKILL)
                    p.popen.wait()
                p.last_rc = p.popen.returncode
                # Anything the process left in its group (a helper child) goes with it.
                _signal_group(p.popen, signal.SIGKILL)
                if p.reader is not None:
                    p.reader.join(timeout=1)
        self.log("all processes stopped")

    def summary(self, rates: dict | None = None, statuses: dict | None = None) -> str:
        lines = [f"run folder: {self.run_dir}   ran {time.monotonic() - self.t0:.1f} s",
                 f"{'process':<14} {'variant':<12} {'restarts':>8} {'exit':>6}  log"]
        for p in self.procs.values():
            variant = f"{p.spec.device}:{p.spec.variant}" if p.spec.device else "-"
            rc = "-" if p.last_rc is None else str(p.last_rc)
            lines.append(f"{p.spec.name:<14} {variant:<12} {p.restarts:>8} {rc:>6}  {p.spec.name}.log")
        if statuses:
            lines.append("")
            lines.append(f"{'node':<14} {'state':<10} inputs not ok / note")
            for n, st in sorted(statuses.items()):
                # A heartbeat's inputs map is whatever its publisher sent: read it defensively.
                inputs = st.get("inputs") if isinstance(st.get("inputs"), dict) else {}
                bad = [f"{k}: {v.get('reason')}" for k, v in inputs.items()
                       if isinstance(v, dict) and not v.get("ok")]
                lines.append(f"{n:<14} {st.get('state', '?'):<10} {'; '.join(bad) or st.get('note', '')}"[:160])
        if rates:
            lines.append("")
            lines.append(f"{'key':<44} {'Hz':>7} {'expected':>8} {'messages':>9}")
            for k, r in sorted(rates.items()):
                exp = r.get("expected_hz")
                flag = ("" if r.get("ok", True) else "  LOW") + (f"  (from {r['via']})" if r.get("via") else "")
                lines.append(f"{k:<44} {r['hz']:>7.2f} {'-' if exp is None else f'{exp:g}':>8} "
                             f"{r['count']:>9}{flag}")
        return "\n".join(lines)


def _signal_group(popen: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(popen.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass
