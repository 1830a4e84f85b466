"""The command line of every script, generated from dataclasses (pure Python: no jax).

A script declares its own run arguments as one dataclass (`Args`) and the config tree it
exposes (`config.Config` or a part of it). Every field becomes a flag whose name, type, default
and help come from the field alone (its annotation and the docstring under it):

- run arguments: `--workdir`, `--resume`, ... (bare names, in the help's first group);
- tree fields: their dotted path, `--td3.num-envs`, `--env.scene.timestep`, in one help group per
  dataclass, plus the bare leaf name (`--num-envs`) where no other exposed field shares it.

Tree flags are overrides: only those given are applied, over a base (a preset, or a saved
checkpoint's config). Bad input exits 2 with one line naming the flag, before any work.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
import typing
from typing import Any

from mjx_clutter import config as config_lib


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of dataclass `cls`, collapsed to one paragraph."""
    import ast
    import inspect

    body = ast.parse(inspect.getsource(cls)).body[0].body
    return {
        a.target.id: " ".join(b.value.value.split())
        for a, b in zip(body, body[1:], strict=False)
        if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr)
    }


def _tuple_of(kind):
    def parse(text: str):
        try:
            return tuple(kind(v) for v in text.split(","))
        except ValueError as e:
            raise argparse.ArgumentTypeError(
                f"expected comma-separated numbers, got {text!r}"
            ) from e

    return parse


def _kind(tp) -> tuple[Any, str | None]:
    """(argparse type or "bool" or a dataclass, metavar) of a resolved annotation."""
    if dataclasses.is_dataclass(tp):
        return tp, None
    if tp is bool:
        return "bool", None
    if tp in (int, float, str):
        return tp, tp.__name__.upper()
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple and args:
        return _tuple_of(args[0]), "A,B,..."
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _kind(inner[0])
    raise TypeError(f"no flag type for {tp!r}")


@dataclasses.dataclass(frozen=True)
class _Leaf:
    path: str  # "td3.num_envs" (tree) or "workdir" (run argument)
    kind: Any
    metavar: str | None
    default: Any
    doc: str


def _leaves(cls: type, prefix: str, exclude: frozenset) -> list[tuple[str, type, list[_Leaf]]]:
    """(dotted prefix, class, its leaves) of `cls` and every nested dataclass, depth first."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    default = cls()
    own: list[_Leaf] = []
    groups: list[tuple[str, type, list[_Leaf]]] = [(prefix, cls, own)]
    for f in dataclasses.fields(cls):
        path = f"{prefix}.{f.name}" if prefix else f.name
        if path in exclude:
            continue
        kind, metavar = _kind(hints[f.name])
        if dataclasses.is_dataclass(kind):
            groups += _leaves(kind, path, exclude)
            continue
        own.append(_Leaf(path, kind, metavar, getattr(default, f.name), docs.get(f.name, "")))
    return groups


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2 (argparse prints usage too)
        self.exit(2, f"error: {message}\n")


def _flag(path: str) -> str:
    return "--" + path.replace("_", "-")


def _default_text(v: Any) -> str:
    if isinstance(v, tuple):
        return ",".join(str(x) for x in v)
    return repr(v) if isinstance(v, str) else str(v)


class CommandLine:
    """The parser of one script: its run `args_cls` and the exposed part of the config tree.

    `tree`: the root dataclass (`config.Config`) or None; `doc`: the script's docstring (its
    first line the description, the lines after the second the epilog); `exclude`: dotted
    paths not exposed; `presets`: preset name -> {path: value} (adds `--preset`, default
    `preset_default`); `tree_note`: what a tree flag overrides (shown in each group's help).
    """

    def __init__(
        self,
        args_cls: type,
        tree: type | None = None,
        *,
        doc: str = "",
        exclude: tuple[str, ...] = (),
        presets: dict[str, dict[str, Any]] | None = None,
        preset_default: str | None = None,
        tree_note: str = "",
    ):
        self.args_cls, self.presets = args_cls, presets
        lines = doc.split("\n")
        self.p = _Parser(
            usage="%(prog)s [flags]  (every flag below; config flags override the base config)",
            description=lines[0],
            epilog="\n".join(lines[2:]),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        run = _leaves(args_cls, "", frozenset())[0][2]
        self.groups = _leaves(tree, "", frozenset(exclude)) if tree is not None else []
        tree_leaves = [leaf for _, _, ls in self.groups for leaf in ls]
        taken = {leaf.path for leaf in run}
        counts: dict[str, int] = {}
        for leaf in tree_leaves:
            name = leaf.path.rsplit(".", 1)[-1]
            counts[name] = counts.get(name, 0) + 1
        self.flag_of: dict[str, str] = {}  # tree path -> the flag shown in messages
        self._aliases: dict[str, list[str]] = {}
        if presets is not None:
            names = sorted(presets)
            self.p.add_argument(
                "--preset",
                choices=names,
                default=preset_default,
                help="start from a named bundle of settings (config.PRESETS); tree flags given "
                "beside it override its values: "
                + "; ".join(f"{n}: {self._preset_text(n)}" for n in names)
                + f" (default {preset_default})",
            )
        for leaf in run:
            self._add(self.p, leaf, [_flag(leaf.path)], dest=leaf.path, suppress=False)
        for prefix, cls, leaves in self.groups:
            if not leaves:
                continue
            doc = (cls.__doc__ or "").strip().split("\n")[0]
            g = self.p.add_argument_group(
                f"{prefix} ({cls.__name__})", f"{doc} {tree_note}".strip()
            )
            for leaf in leaves:
                name = leaf.path.rsplit(".", 1)[-1]
                flags = [_flag(leaf.path)]
                if counts[name] == 1 and name not in taken:
                    flags.append(_flag(name))
                self.flag_of[leaf.path] = flags[-1]  # the short form, unless typed otherwise
                self._aliases[leaf.path] = flags
                self._add(g, leaf, flags, dest="tree:" + leaf.path, suppress=True)

    def _preset_text(self, name: str) -> str:
        return " ".join(to_argv(self.presets[name])) or "the defaults"

    @staticmethod
    def _add(g, leaf: _Leaf, flags: list[str], dest: str, suppress: bool) -> None:
        default = argparse.SUPPRESS if suppress else leaf.default
        help_ = f"{leaf.doc} (default {_default_text(leaf.default)})".replace("%", "%%")
        if leaf.kind == "bool":
            g.add_argument(*flags, dest=dest, action=argparse.BooleanOptionalAction,
                           default=default, help=help_)  # fmt: skip
            return
        g.add_argument(*flags, dest=dest, type=leaf.kind, default=default, metavar=leaf.metavar,
                       help=help_)  # fmt: skip

    def parse(self, argv: list[str] | None = None) -> tuple[Any, dict[str, Any], str | None]:
        """(run arguments, tree overrides {dotted path: value} in the order given, preset)."""
        argv = sys.argv[1:] if argv is None else list(argv)
        ns = vars(self.p.parse_args(argv))
        given = {a.split("=")[0] for a in argv if a.startswith("--")}
        for path, forms in self._aliases.items():  # messages name the flag as it was typed
            self.flag_of[path] = forms[-1]
            for a in forms:
                if a in given or "--no-" + a[2:] in given:
                    self.flag_of[path] = a
        preset = ns.pop("preset", None)
        over = {k[5:]: v for k, v in ns.items() if k.startswith("tree:")}
        run = {k: v for k, v in ns.items() if not k.startswith("tree:")}
        return self.args_cls(**run), over, preset

    def build(self, base: Any, overrides: dict[str, Any], preset: str | None = None) -> Any:
        """`base` (a tree instance) with preset `preset`'s values, then `overrides`, applied.
        ValueError (one line naming the flag) on a value a dataclass refuses."""
        values = dict(self.presets.get(preset, {}) if self.presets and preset else {})
        values.update(overrides)
        return apply(base, values, self.flag_of)


def apply(base: Any, values: dict[str, Any], flag_of: dict[str, str] | None = None) -> Any:
    """`base` (a dataclass tree) with each {dotted path: value} replaced, inner dataclasses
    rebuilt first; a refused value raises ValueError naming its flag (`flag_of`) or path."""
    flag_of = flag_of or {}
    nested: dict[str, dict[str, Any]] = {}
    here: dict[str, Any] = {}
    for path, v in values.items():
        head, _, rest = path.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = v
        else:
            here[path] = v
    names = {f.name for f in dataclasses.fields(base)}
    for k in list(here) + list(nested):
        if k not in names:
            raise ValueError(f"{type(base).__name__} has no field {k!r}")
    for head, sub in nested.items():
        sub_flags = {p[len(head) + 1 :]: f for p, f in flag_of.items() if p.startswith(head + ".")}
        here[head] = apply(getattr(base, head), sub, sub_flags)
    try:
        return dataclasses.replace(base, **here)
    except config_lib.ConfigError as e:
        flag = flag_of.get(e.field, _flag(e.field))
        # Fields the message names beside its own are named by their flags too.
        msg = re.sub(
            r"\b[a-z][a-z0-9_]*\b",
            lambda m: flag_of.get(m.group(0), m.group(0)) if m.group(0) in names else m.group(0),
            e.msg,
        )
        raise ValueError(f"{flag}: {msg}") from None


def to_argv(values: dict[str, Any]) -> list[str]:
    """Flags that set {dotted path: value} (for a command printed in a report)."""
    out: list[str] = []
    for k, v in values.items():
        if isinstance(v, bool):
            out.append(_flag(k) if v else "--no-" + _flag(k)[2:])
        else:
            out += [_flag(k), _default_text(v).strip("'")]
    return out


def fail(msg: str) -> int:
    """Print one error line on stderr; the exit code 2."""
    print(f"error: {msg}", file=sys.stderr)
    return 2
