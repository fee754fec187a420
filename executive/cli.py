"""``surgex``: validate, show, schema, skills, run — and the commands backends contribute.

Exit codes: 0 success; 1 a run that did not succeed (failed, aborted, faulted); 2 invalid input
(a tree or config with errors, an unknown option). Errors in user input are printed as
``file:line:col: error: message`` lines, never as a traceback.

Other packages add sub-commands through the ``surgex.commands`` entry-point group (the twin
adds ``surgex sim …``); each entry is a callable ``register(subparsers)``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

from executive import registry
from executive.registry import RegistryError

if TYPE_CHECKING:
    from executive.console import EventFeed
    from executive.session import Session
    from executive.supervisor import RunState

EXIT_OK = 0
EXIT_RUN_FAILED = 1
EXIT_INVALID = 2


def _cmd_validate(args: argparse.Namespace) -> int:
    from executive.tree.diagnostics import format_diagnostics
    from executive.tree.loader import TreeLoadError, load_tree

    worst = EXIT_OK
    for path in args.trees:
        try:
            loaded = load_tree(Path(path), strict=args.strict)
        except TreeLoadError as exc:
            print(format_diagnostics(exc.diagnostics), file=sys.stderr)
            worst = EXIT_INVALID
            continue
        if loaded.warnings:
            print(format_diagnostics(loaded.warnings), file=sys.stderr)
        print(f"{path}: ok ({loaded.spec.name} v{loaded.spec.version})")
    return worst


def _cmd_show(args: argparse.Namespace) -> int:
    from executive.tree.diagnostics import format_diagnostics
    from executive.tree.loader import TreeLoadError, load_tree
    from executive.tree.render import render_ascii, render_dot

    try:
        loaded = load_tree(Path(args.tree))
    except TreeLoadError as exc:
        print(format_diagnostics(exc.diagnostics), file=sys.stderr)
        return EXIT_INVALID
    print(render_dot(loaded) if args.dot else render_ascii(loaded))
    return EXIT_OK


def _cmd_schema(args: argparse.Namespace) -> int:
    from executive.tree.schema import tree_json_schema

    text = json.dumps(tree_json_schema(), indent=2)
    if args.out:
        Path(args.out).write_text(text + "\n")
    else:
        print(text)
    return EXIT_OK


def _cmd_skills(args: argparse.Namespace) -> int:
    for name in registry.skills.names():
        cls = registry.skills.get(name)
        flags = [f for f in ("motion", "irreversible", "requests_energy") if getattr(cls, f, False)]
        doc = (cls.__doc__ or "").strip().splitlines()
        print(f"{name}{' [' + ', '.join(flags) + ']' if flags else ''}"
              f"{' — ' + doc[0] if doc else ''}")
        for field_name, info in cls.Params.model_fields.items():
            schema = cls.Params.model_json_schema().get("properties", {}).get(field_name, {})
            unit = schema.get("description", "")
            default = "required" if info.is_required() else f"default {info.default!r}"
            print(f"    {field_name}: {default}{'; ' + unit if unit else ''}")
    return EXIT_OK


def _cmd_run(args: argparse.Namespace) -> int:
    from executive.config import RunConfig, load_run_config
    from executive.session import ArmingError, Session
    from executive.tree.diagnostics import format_diagnostics
    from executive.tree.loader import TreeLoadError, load_tree

    problem = _check_operator_options(args)
    if problem:
        print(f"surgex run: {problem}", file=sys.stderr)
        return EXIT_INVALID
    try:
        loaded = load_tree(Path(args.tree))
        config = load_run_config(args.config)
    except TreeLoadError as exc:
        print(format_diagnostics(exc.diagnostics), file=sys.stderr)
        return EXIT_INVALID
    overrides: dict[str, Any] = {}
    if args.autonomy:
        overrides["autonomy"] = args.autonomy
    if args.auto_confirm:
        overrides["auto_confirm"] = True
    backend = config.backend
    if args.backend:
        backend = backend.model_copy(update={"type": args.backend})
    backend_options = dict(backend.options)
    if args.perception:
        backend_options["perception"] = args.perception
    if args.bias_mm is not None:
        backend_options["bias_mm"] = args.bias_mm
    if backend is not config.backend or backend_options != backend.options:
        overrides["backend"] = backend.model_copy(update={"options": backend_options})
    if args.no_visual_correction:
        overrides["visual_correction"] = False
    if args.max_duration is not None:
        overrides["max_duration"] = args.max_duration
    if overrides:
        config = RunConfig.model_validate({**config.model_dump(), **overrides})
    out = Path(args.out) if args.out else None
    feed = None
    if args.console:
        from executive.console import EventFeed

        feed = EventFeed()
    try:
        session = Session.create(
            loaded, config, seed=args.seed, out=out,
            console=sys.stdout if feed is None else feed,
            confirm_hardware=args.arm_hardware, overwrite=args.overwrite,
        )
    except (ArmingError, RegistryError, ValueError, FileExistsError) as exc:
        print(f"surgex run: {exc}", file=sys.stderr)
        return EXIT_INVALID
    session.runner.pace_to_wall_clock = args.realtime
    print(f"surgex run: {loaded.spec.name} v{loaded.spec.version} on backend "
          f"'{config.backend.type}', autonomy {config.autonomy.value}, seed {args.seed}")
    notice = getattr(session.backend, "notice", "")
    if notice:
        print(f"note: {notice}")
    state = _run_supervised(session, args, feed)
    print(json.dumps(session.summary, indent=2))
    if out is not None:
        print(f"audit log: {out / 'events.jsonl'}")
    holding = session.summary["metrics"].get("attachments_holding")
    if state.value == "succeeded" and holding:
        # Only a backend with ground truth (the twin) can know; there the run must not pass
        # for a separation it did not achieve.
        print(f"surgex run: false separation: the tree called the gallbladder separated, and "
              f"the backend's ground truth has {holding} attachment(s) still holding",
              file=sys.stderr)
        return EXIT_RUN_FAILED
    return EXIT_OK if state.value == "succeeded" else EXIT_RUN_FAILED


def _check_operator_options(args: argparse.Namespace) -> str:
    """What is wrong with --console / --commands, or "" (checked before a run is created)."""
    if args.console:
        try:
            import textual  # noqa: F401
        except ImportError:
            return "--console needs the 'textual' package: pip install textual"
        if args.commands == "-":
            return ("--console reads the keyboard from the terminal, so --commands - cannot "
                    "share stdin with it; give --commands a FIFO (mkfifo) instead")
    if args.commands not in (None, "-") and not Path(args.commands).exists():
        return (f"--commands {args.commands}: no such file or FIFO "
                f"(create one with: mkfifo {args.commands})")
    return ""


def _run_supervised(
    session: Session, args: argparse.Namespace, feed: EventFeed | None
) -> RunState:
    """Run the session with the operator inputs asked for: --commands, --console, or neither.

    The command reader starts when the run does (the supervisor entering ``running``), so a
    script piped in (``printf 'pause\\nresume\\nabort\\n' | surgex run … --commands -``)
    acts on the running tree rather than being refused while the run is still idle. Until then
    its lines wait in the pipe.
    """
    from executive.operator_input import (
        CommandDispatcher,
        OperatorInput,
        favour_operator_threads,
    )
    from executive.supervisor import CommandSource
    from executive.supervisor import RunState as State

    def answer(message: str) -> None:
        print(f"surgex: {message}", file=sys.stderr, flush=True)

    dispatcher = CommandDispatcher(session.supervisor, events=session.recorder,
                                   reply=answer if feed is None else feed.say,
                                   deadman=session.runtime.deadman)
    reader = None
    if args.commands is not None:
        reader = OperatorInput(dispatcher, args.commands,
                               source=CommandSource(args.commands_source))

        def start_reading(old: State, new: State, reason: str) -> None:
            if new is State.RUNNING and not reader.started:
                reader.start()

        session.supervisor.add_listener(start_reading)
    # An abort from a reader or a key must not wait 5 ms for the GIL behind a busy tick.
    attached = reader is not None or feed is not None
    switch_interval = favour_operator_threads() if attached else None
    try:
        if feed is not None:
            from executive.console import supervise

            return supervise(session, feed, dispatcher)
        return session.run()
    finally:
        dispatcher.close()
        if reader is not None:
            reader.stop()
        if switch_interval is not None:
            sys.setswitchinterval(switch_interval)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="surgex", description="Surgical task executive: behaviour trees for the dVRK."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("validate", help="validate tree files (exit 2 when invalid)")
    p.add_argument("trees", nargs="+", metavar="TREE")
    p.add_argument("--strict", action="store_true", help="safety-lint warnings become errors")
    p.set_defaults(func=_cmd_validate)

    p = sub.add_parser("show", help="print a tree (ASCII, or Graphviz with --dot)")
    p.add_argument("tree", metavar="TREE")
    p.add_argument("--dot", action="store_true")
    p.set_defaults(func=_cmd_show)

    p = sub.add_parser("schema", help="JSON Schema of tree files, with every registered skill")
    p.add_argument("--out", metavar="FILE")
    p.set_defaults(func=_cmd_schema)

    p = sub.add_parser("skills", help="list registered skills with parameters and defaults")
    p.set_defaults(func=_cmd_skills)

    p = sub.add_parser("run", help="run a tree")
    p.add_argument("tree", metavar="TREE")
    p.add_argument("--config", metavar="FILE", help="run config YAML (default: built-in)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", metavar="DIR", help="write events.jsonl and summary.json here")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the audit log of an earlier run in --out")
    p.add_argument("--realtime", action="store_true", help="pace ticks to the wall clock")
    p.add_argument("--autonomy", choices=["full", "supervised", "step"])
    p.add_argument("--auto-confirm", action="store_true",
                   help="confirm every checkpoint automatically (unattended runs, CI)")
    p.add_argument("--backend", help="override the config's backend type (e.g. sim, fake)")
    p.add_argument("--max-duration", type=float, metavar="S")
    p.add_argument("--perception",
                   help="perception backends of the twin: oracle (ground-truth masks and "
                        "keypoints, the default) or builtin (the learned segmentation and "
                        "keypoint networks)")
    p.add_argument("--bias-mm", type=float, metavar="MM",
                   help="kinematic bias of the twin's arms (the paper's ablation)")
    p.add_argument("--no-visual-correction", action="store_true",
                   help="drive on raw kinematics (the paper's ablation)")
    p.add_argument("--arm-hardware", action="store_true",
                   help="runtime confirmation that real hardware may be driven (§8.13)")
    p.add_argument("--console", action="store_true",
                   help="supervise in a terminal UI: space pause/resume, a/Esc abort, c confirm, "
                        "r reset, q quit after the run")
    p.add_argument("--commands", metavar="PATH|-",
                   help="read operator commands, one a line (pause, resume, abort, confirm, "
                        "reset, start; or the keys' letters), from a FIFO, a file or stdin (-)")
    p.add_argument("--commands-source", choices=["console", "pedal"], default="console",
                   help="the source --commands' lines are logged with (default: console)")
    p.set_defaults(func=_cmd_run)

    for ep in metadata.entry_points(group="surgex.commands"):
        try:
            ep.load()(sub)
        except ImportError as exc:  # a broken plugin must not take the core commands down
            print(f"surgex: command plugin {ep.name!r} unavailable: {exc}", file=sys.stderr)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.func(args)
    except RegistryError as exc:
        print(f"surgex: {exc}", file=sys.stderr)
        return EXIT_INVALID
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
