"""Writes the Inputs / Outputs / Parameters tables of every node into the README of its folder.

    .venv/bin/python deploy/gen_readmes.py           # rewrite the generated regions, print the files that changed
    .venv/bin/python deploy/gen_readmes.py --check   # exit 1 naming every README that is out of date

The nodes are the processes of ``deploy/processes.toml`` (a device's ``mock`` and ``real`` variants both); each
table is read from the code, never written by hand: inputs and outputs from the node's core declaration
(``bus.core.Core`` subclass: ``inputs``, ``outputs``, ``rate_hz``, ``wake_on``, ``intermittent``) joined with the
key table (``bus/keys.py``) and the message schemas (``bus/messages.py``); parameters from the module's
``add_args(parser)``. The flags every node shares (``bus/session.py``, ``bus/shell.py``) are one table in
``bus/README.md``. Importing a node module builds nothing (no model, no world): only class attributes and parsers
are read.

Only the region between ``<!-- generated: nodes -->`` and ``<!-- end generated -->`` of a README is rewritten
(atomically); a README without the region gets it appended. It lives here, outside the packages, because it
imports every layer (``nodes``, ``drivers``, ``drivers_mock``): no package may (``tests/test_import_rules.py``).
"""

from __future__ import annotations

import argparse
import functools
import importlib
import inspect
import os
import sys
import tomllib
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:  # run as a script, sys.path[0] is deploy/, not the repository
    sys.path.insert(0, str(REPO))

from atomic_file import write_text_atomic  # noqa: E402
from bus import keys as K  # noqa: E402
from bus import messages as M  # noqa: E402
from bus.core import Core  # noqa: E402
from bus.session import add_bus_args  # noqa: E402
from bus.shell import add_node_args  # noqa: E402

BEGIN = "<!-- generated: nodes -->"
END = "<!-- end generated -->"
PROCESSES = REPO / "deploy" / "processes.toml"
COMMAND = "deploy/gen_readmes.py"
SHARED_ANCHOR = "../bus/README.md#flags-every-node-takes"


class GenError(Exception):
    """A process list, node module or README the generator cannot read; the message names it."""


@dataclass
class Node:
    process: str  # name in the process list
    variant: str | None  # a device's mock / real, None for a plain command
    module: str  # what ``python -m`` runs
    folder: str  # top-level folder whose README holds the tables
    core: type[Core] | None  # None for the router (it routes every key, holds no core)
    doc_module: str  # whose docstring's first sentence says what the node is
    parser: argparse.ArgumentParser  # the node's own arguments and whichever shared flags it takes


# -- finding the nodes --------------------------------------------------------------------------------------------
def _module_of(argv: list[str], where: str) -> list[str]:
    """The ``-m`` module and the words after it, of one argv of the process list."""
    if "-m" not in argv or argv.index("-m") + 1 >= len(argv):
        raise GenError(f"{where}: the command {argv} does not run a module (python -m ...)")
    i = argv.index("-m")
    return argv[i + 1:]


def processes(path: Path = PROCESSES) -> list[tuple[str, str | None, list[str]]]:
    """(process, variant, argv after ``-m``) for every node of the process list, in its order."""
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise GenError(f"{path}: cannot read the process list: {e}") from None
    out = []
    for proc in doc.get("process", []):
        name = proc.get("name")
        if not name:
            raise GenError(f"{path}: a [[process]] has no name")
        if proc.get("oneshot") is True:
            continue  # a step that prepares a file and exits (the town's routes): no node, no tables
        if "command" in proc:
            out.append((name, None, _module_of(proc["command"], f"{path}: {name}")))
        for variant in ("mock", "real"):  # the replay template plays a recording: a tool, not a node
            if variant in proc:
                out.append((name, variant, _module_of(proc[variant], f"{path}: {name}.{variant}")))
    return out


@contextmanager
def _no_project_env():
    """Some defaults come from the environment (``DEEPIPC_LOG_LEVEL``, ``DEEPIPC_RUN_DIR``): the tables show them
    unset, so they do not depend on the shell that ran the generator."""
    saved = {k: v for k, v in os.environ.items() if k.startswith("DEEPIPC_")}
    for k in saved:
        del os.environ[k]
    try:
        yield
    finally:
        os.environ.update(saved)


def _parser(prog: str) -> argparse.ArgumentParser:
    return argparse.ArgumentParser(prog=prog, allow_abbrev=False, add_help=False)


@functools.cache
def shared_parser() -> argparse.ArgumentParser:
    """The flags ``bus.shell.node_main`` gives every node before its own."""
    p = _parser("node")
    with _no_project_env():
        add_bus_args(p)
        add_node_args(p, "<node>")
    return p


def _core_of(mod, where: str) -> type[Core]:
    cores = [c for _, c in inspect.getmembers(mod, inspect.isclass)
             if issubclass(c, Core) and c.__module__ == mod.__name__]
    if len(cores) != 1:
        raise GenError(f"{where}: module {mod.__name__} defines {len(cores)} bus.core.Core subclasses "
                       f"({', '.join(c.__name__ for c in cores) or 'none'}); a node module defines exactly one")
    return cores[0]


def load_node(process: str, variant: str | None, words: list[str]) -> Node:
    where = f"{PROCESSES.relative_to(REPO)}: {process}" + (f".{variant}" if variant else "")
    module = words[0]
    if module == "nodes":  # a ``deepipc`` subcommand: its argument builder and target live in nodes.cli
        from nodes.cli import COMMANDS, PLUGINS

        if len(words) < 2 or (words[1] not in COMMANDS and words[1] not in PLUGINS):
            raise GenError(f"{where}: `python -m nodes {' '.join(words[1:2])}` is not a deepipc subcommand")
        p = _parser(f"deepipc {words[1]}")
        if words[1] in PLUGINS:  # its arguments live with its module
            run_module = PLUGINS[words[1]][1]
            with _no_project_env():
                importlib.import_module(run_module).add_arguments(p)
        else:
            _, builder, target = COMMANDS[words[1]]
            with _no_project_env():
                builder(p)
            run_module = target.split(":")[0]
        return Node(process, variant, f"nodes {words[1]}", run_module.split(".")[0], None, run_module, p)
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        raise GenError(f"{where}: cannot import {module}: {e}") from None
    add_args = getattr(mod, "add_args", None)
    if not callable(add_args):
        raise GenError(f"{where}: module {module} has no add_args(parser)")
    p = _parser(f"python -m {module}")
    with _no_project_env():  # as node_main builds it: the shared flags, then the node's own
        add_bus_args(p)
        add_node_args(p, process)
        add_args(p)
    return Node(process, variant, module, module.split(".")[0], _core_of(mod, where), module, p)


def nodes() -> list[Node]:
    return [load_node(*proc) for proc in processes()]


# -- rendering ----------------------------------------------------------------------------------------------------
def cell(text: str) -> str:
    """Plain text for a table cell: a pipe would end the cell, a <word> would vanish as an HTML tag."""
    return " ".join(str(text).split()).replace("|", "\\|").replace("<", "&lt;").replace(">", "&gt;")


def code(text: str) -> str:
    return "`" + str(text).replace("|", "\\|") + "`"


def _num(x: float | None) -> str:
    return "-" if x is None else f"{x:g}"


def _rate(hz: float) -> str:
    return "event" if hz == 0 else f"{hz:g}"  # the key table's 0: published on change


def fields_of(msg_type: str, version: int) -> str:
    """A message's fields and arrays in one line: ``name`` (``?`` when optional), arrays with dtype and shape."""
    s = M.schema(msg_type, version)
    parts = [code(n + ("" if f.required else "?")) for n, f in s.fields.items()]
    parts += [code(f"{n}{'' if a.required else '?'}: {a.dtype}[{','.join(map(str, a.shape))}]")
              for n, a in s.arrays.items()]
    return ", ".join(parts)


def _qos(q: K.Qos) -> str:
    return f"{q.congestion}, {q.priority}" + (", express" if q.express else "")


def _inputs_table(core: type[Core]) -> list[str]:
    if not core.inputs:
        return ["None: what it publishes comes from its device."]
    rows = ["| input | key (under `ipc/v1/<vehicle>/`) | message | rate Hz | stale after s | fields | note |",
            "|---|---|---|---|---|---|---|"]
    for name, kname in core.inputs.items():
        s = K.spec(kname)
        note = []
        if name in core.wake_on:
            note.append("each arrival steps the core")
        if name in core.intermittent:
            note.append("published only at times: stale is its normal end")
        if s.sim_only:
            note.append("simulated world only")
        rows.append(f"| {code(name)} | {code(s.name)} (`{s.suffix}`) | {s.msg_type} v{s.version} | "
                    f"{_rate(s.rate_hz)} | {_num(s.stale_s)} | {fields_of(s.msg_type, s.version)} | "
                    f"{cell('; '.join(note)) or '-'} |")
    return rows


def _outputs_table(core: type[Core]) -> list[str]:
    if not core.outputs:
        return ["None besides its status heartbeat (`node.status`)."]
    rows = ["| key (under `ipc/v1/<vehicle>/`) | message | rate Hz | stale after s | QoS | fields |",
            "|---|---|---|---|---|---|"]
    for kname in core.outputs:
        s = K.spec(kname)
        sim = ", simulated world only" if s.sim_only else ""
        rows.append(f"| {code(s.name)} (`{s.suffix}`){sim} | {s.msg_type} v{s.version} | {_rate(s.rate_hz)} | "
                    f"{_num(s.stale_s)} | {_qos(s.qos)} | {fields_of(s.msg_type, s.version)} |")
    return rows


def _default(action: argparse.Action) -> str:
    d = action.default
    if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
        return "on" if d else "off"
    if d is None or d == []:
        return "-"
    if d == "":
        return '`""`'  # an empty code span would show nothing
    if isinstance(d, str) and Path(d).is_absolute() and Path(d).is_relative_to(REPO):
        d = Path(d).relative_to(REPO)  # the same on every checkout
    return code(d)


def _type(action: argparse.Action) -> str:
    if action.nargs == 0:
        return "flag"
    if action.choices is not None:
        t = "{" + ", ".join(map(str, action.choices)) + "}"
    elif action.metavar:
        t = str(action.metavar)
    else:
        t = getattr(action.type, "__name__", "str") if action.type is not None else "str"
    return cell(t) + (" (repeatable)" if isinstance(action, argparse._AppendAction) else "")


def _help(action: argparse.Action, prog: str) -> str:
    text = action.help or ""
    if "%" in text:  # argparse's own expansion of %(default)s and the like
        params = {k: v for k, v in vars(action).items() if v is not argparse.SUPPRESS}
        text = text % dict(params, prog=prog)
    return cell(text) or "-"


def _options(parser: argparse.ArgumentParser, skip: set[str]) -> list[argparse.Action]:
    return [a for a in parser._actions
            if not isinstance(a, argparse._HelpAction) and not (set(a.option_strings) & skip)]


def params_table(parser: argparse.ArgumentParser, skip: set[str] = frozenset()) -> list[str]:
    acts = _options(parser, skip)
    if not acts:
        return ["None of its own."]
    rows = ["| parameter | type | default | what |", "|---|---|---|---|"]
    for a in acts:
        name = ", ".join(code(o) for o in a.option_strings) or code(a.metavar or a.dest)
        rows.append(f"| {name} | {_type(a)} | {_default(a)} | {_help(a, parser.prog)} |")
    return rows


def _first_sentence(mod_name: str) -> str:
    """The first sentence of a module's docstring, as markdown prose (not a table cell: nothing to escape)."""
    doc = inspect.getdoc(importlib.import_module(mod_name)) or ""
    lines = []
    for line in doc.split("\n\n")[0].splitlines():
        lines.append(line.strip())
        if line.rstrip().endswith("."):
            break
    return " ".join(lines).replace("``", "`")  # reStructuredText's literals, as markdown's


def _shared_note(node: Node) -> str:
    shared = {o for a in _options(shared_parser(), set()) for o in a.option_strings}
    own = {o for a in node.parser._actions for o in a.option_strings}
    lacking = sorted(o for o in shared - own if o.startswith("--"))
    link = SHARED_ANCHOR if node.folder != "bus" else "#" + SHARED_ANCHOR.split("#")[1]
    return (f"Also takes [the flags every node takes]({link})"
            + (f", except {', '.join(code(o) for o in lacking)}" if lacking else "") + ".")


def node_section(node: Node) -> list[str]:
    title = node.process + (f" ({node.variant})" if node.variant else "")
    if node.core is None:
        # A tool without a core says what it reads and writes in its module's IO_DOC; the router forwards.
        io = getattr(importlib.import_module(node.doc_module), "IO_DOC", None) or (
            "none of its own (no core): it forwards every key between the sessions that connect to it and "
            "publishes only its liveliness token.")
        lines = [f"### {title}: `python -m {node.module}`", "", _first_sentence(node.doc_module), "",
                 f"**Inputs and outputs**: {io}"]
    else:
        c = node.core
        if c.rate_hz > 0:
            steps = f"steps at {c.rate_hz:g} Hz"
            if c.wake_on:
                steps += f" and on each arrival of {', '.join(code(w) for w in c.wake_on)}"
        else:
            steps = f"steps on each arrival of {', '.join(code(w) for w in c.wake_on) or 'nothing'}"
        lines = [f"### {title}: `python -m {node.module}`", "",
                 f"{_first_sentence(node.doc_module)} Core `{c.__module__}.{c.__qualname__}` "
                 f"(name `{c.name}`): {steps}.", "", "**Inputs**", ""] + _inputs_table(c) + [
                 "", "**Outputs**", ""] + _outputs_table(c)
    shared = {o for a in _options(shared_parser(), set()) for o in a.option_strings}
    lines += ["", "**Parameters**", ""] + params_table(node.parser, shared) + ["", _shared_note(node)]
    return lines


def shared_section() -> list[str]:
    return ["### Flags every node takes", "",
            "Given by `bus.shell.node_main` (the Zenoh flags from `bus.session.add_bus_args`, the node's identity "
            "from `bus.shell.add_node_args`) before the node's own; `<node>` is the node's process name.", ""] + \
        params_table(shared_parser())


def region(folder: str, ns: list[Node]) -> str:
    """The generated region of ``folder``'s README (markers included)."""
    body: list[str] = [BEGIN, f"<!-- written by {COMMAND} from the code: edit the code, then run it -->", ""]
    if folder == "bus":
        body += shared_section() + [""]
    for n in ns:
        body += node_section(n) + [""]
    return "\n".join(body + [END])


def regions() -> dict[str, str]:
    """folder -> generated region, for every folder that holds a node (and bus/, for the shared flags)."""
    by_folder: dict[str, list[Node]] = {"bus": []}
    for n in nodes():
        by_folder.setdefault(n.folder, []).append(n)
    return {f: region(f, ns) for f, ns in by_folder.items()}


# -- writing ------------------------------------------------------------------------------------------------------
def updated(text: str, new_region: str, path: Path) -> str:
    if text.count(BEGIN) > 1 or text.count(END) > 1:
        raise GenError(f"{path}: more than one generated region")
    if BEGIN not in text:
        if END in text:
            raise GenError(f"{path}: {END} without {BEGIN}")
        return text.rstrip("\n") + "\n\n## Nodes\n\n" + new_region + "\n"
    head, rest = text.split(BEGIN, 1)
    if END not in rest:
        raise GenError(f"{path}: {BEGIN} without {END}")
    return head + new_region + rest.split(END, 1)[1]


def stale(root: Path = REPO) -> dict[Path, str]:
    """README -> its up-to-date text, for every README under ``root`` whose generated region is out of date."""
    out = {}
    for folder, new_region in regions().items():
        path = root / folder / "README.md"
        if not path.is_file():
            raise GenError(f"{path}: missing; every top-level folder has a README.md")
        text = path.read_text()
        new = updated(text, new_region, path)
        if new != text:
            out[path] = new
    return out


def _shown(path: Path, root: Path) -> str:
    return str(path.relative_to(root)) if path.is_relative_to(root) else str(path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog=COMMAND, description=__doc__.split("\n\n")[0], allow_abbrev=False)
    p.add_argument("--check", action="store_true", help="change nothing; exit 1 naming each README out of date")
    p.add_argument("--root", type=Path, default=REPO, help="the tree whose READMEs are read (default: this one)")
    args = p.parse_args(argv)
    try:
        todo = stale(args.root)
    except GenError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for path, text in todo.items():
        if args.check:
            print(f"stale: {_shown(path, args.root)} (run: .venv/bin/python {COMMAND})")
        else:
            write_text_atomic(path, text)
            print(f"wrote {_shown(path, args.root)}")
    return 1 if args.check and todo else 0


if __name__ == "__main__":
    raise SystemExit(main())
