"""Refuse a pickle by its opcodes, before anything unpickles it.

:func:`scan_pickle` walks a pickle with :func:`pickletools.genops` (which only parses; it
builds no objects and calls nothing) and refuses it when it holds an opcode outside a safe
set, references a global outside an allow-list, or is longer than a bound. Containers and
scalars come from their own opcodes (``EMPTY_DICT``, ``BINBYTES``, ...), so plain data needs
no global at all; every way a pickle can reach a callable (``GLOBAL``/``STACK_GLOBAL``/``EXT*``
to fetch it, ``REDUCE``/``BUILD``/``INST``/``OBJ``/``NEWOBJ*`` to call it, ``PERSID`` to hand
control to the loader) is named in :data:`CODE_OPCODES`.

It also follows the pickle's stack, tracking how deeply each value nests, and refuses nesting
deeper than :data:`MAX_PICKLE_DEPTH`: hashing a tuple nested 190,000 deep (a 190 KB pickle
whose dict key it is) overflows CPython's C stack and kills the process during unpickling.
Memo indices are bounded too (the C unpickler allocates its memo up to twice the index).
"""

from __future__ import annotations

import pickletools
from collections.abc import Iterable

from ..errors import ArtifactError, UnsafePickleError

__all__ = ["DATA_OPCODES", "CODE_OPCODES", "MAX_PICKLE_OPCODES", "MAX_PICKLE_DEPTH",
           "scan_pickle"]

#: Opcodes that build plain data (containers, scalars, memo bookkeeping): no callable is reached.
DATA_OPCODES: frozenset[str] = frozenset({
    "PROTO", "FRAME", "STOP", "MARK", "POP", "POP_MARK", "DUP",
    "EMPTY_DICT", "DICT", "SETITEM", "SETITEMS", "EMPTY_LIST", "LIST", "APPEND", "APPENDS",
    "EMPTY_TUPLE", "TUPLE", "TUPLE1", "TUPLE2", "TUPLE3", "EMPTY_SET", "ADDITEMS", "FROZENSET",
    "NONE", "NEWTRUE", "NEWFALSE", "INT", "BININT", "BININT1", "BININT2", "LONG", "LONG1", "LONG4",
    "FLOAT", "BINFLOAT", "STRING", "BINSTRING", "SHORT_BINSTRING", "UNICODE", "BINUNICODE",
    "SHORT_BINUNICODE", "BINUNICODE8", "BINBYTES", "SHORT_BINBYTES", "BINBYTES8",
    "MEMOIZE", "PUT", "BINPUT", "LONG_BINPUT", "GET", "BINGET", "LONG_BINGET",
})
#: Opcodes that fetch or call code (or hand an object to the loader's persistent_load).
CODE_OPCODES: frozenset[str] = frozenset({
    "GLOBAL", "STACK_GLOBAL", "REDUCE", "BUILD", "INST", "OBJ", "NEWOBJ", "NEWOBJ_EX",
    "PERSID", "BINPERSID", "EXT1", "EXT2", "EXT4",
})
#: Most opcodes a scanned pickle may have (a real ``.d3`` outer pickle has about 20, the
#: state-dict pickle of a d3rlpy checkpoint a few thousand); bounds what unpickling can build.
MAX_PICKLE_OPCODES = 200_000
#: Deepest container nesting (a ``.d3`` file nests 1 deep, a d3rlpy state-dict pickle about 6).
MAX_PICKLE_DEPTH = 64

_STRING_OPS = frozenset({"STRING", "BINSTRING", "SHORT_BINSTRING", "UNICODE", "BINUNICODE",
                         "SHORT_BINUNICODE", "BINUNICODE8"})
_GET_OPS = frozenset({"GET", "BINGET", "LONG_BINGET"})
_PUT_OPS = frozenset({"PUT", "BINPUT", "LONG_BINPUT"})
_EMPTY_OPS = frozenset({"EMPTY_DICT", "EMPTY_LIST", "EMPTY_TUPLE", "EMPTY_SET"})
_FROM_MARK_OPS = frozenset({"TUPLE", "LIST", "DICT", "FROZENSET"})
_INTO_TOP_OPS = frozenset({"APPENDS", "SETITEMS", "ADDITEMS"})
_TUPLE_N = {"TUPLE1": 1, "TUPLE2": 2, "TUPLE3": 3}
_NO_STACK_OPS = frozenset({"PROTO", "FRAME", "STOP"})


class _Depths:
    """The pickle's stack, each value replaced by how deeply it nests containers."""

    def __init__(self) -> None:
        self.stack: list[int] = []
        self.marks: list[int] = []
        self.memo: dict[int, int] = {}

    def pop(self, n: int = 1) -> list[int]:
        if n > len(self.stack) - (self.marks[-1] if self.marks else 0):
            raise ValueError("stack underflow")
        out = self.stack[len(self.stack) - n:]
        del self.stack[len(self.stack) - n:]
        return out

    def pop_mark(self) -> list[int]:
        if not self.marks:
            raise ValueError("no MARK to pop to")
        at = self.marks.pop()
        out = self.stack[at:]
        del self.stack[at:]
        return out

    def into_top(self, items: list[int]) -> None:
        if not self.stack:
            raise ValueError("stack underflow")
        self.stack[-1] = max(self.stack[-1], 1 + max(items, default=0))

    def step(self, name: str, arg: object) -> None:
        """Apply one opcode (of :data:`DATA_OPCODES` or the code opcodes torch uses)."""
        if name in _NO_STACK_OPS:
            return
        if name == "MARK":
            self.marks.append(len(self.stack))
        elif name in _EMPTY_OPS:
            self.stack.append(1)
        elif name in _FROM_MARK_OPS:
            self.stack.append(1 + max(self.pop_mark(), default=0))
        elif name in _TUPLE_N:
            self.stack.append(1 + max(self.pop(_TUPLE_N[name])))
        elif name in ("APPEND", "SETITEM"):
            self.into_top(self.pop(1 if name == "APPEND" else 2))
        elif name in _INTO_TOP_OPS:
            self.into_top(self.pop_mark())
        elif name == "POP":
            if self.marks and self.marks[-1] == len(self.stack):
                self.marks.pop()
            else:
                self.pop()
        elif name == "POP_MARK":
            self.pop_mark()
        elif name == "DUP":
            self.stack.append(self.pop()[0])
            self.stack.append(self.stack[-1])
        elif name in _PUT_OPS or name == "MEMOIZE":
            if not self.stack:
                raise ValueError("nothing to memoize")
            self.memo[len(self.memo) if name == "MEMOIZE" else int(arg)] = self.stack[-1]  # type: ignore[call-overload]
        elif name in _GET_OPS:
            if int(arg) not in self.memo:  # type: ignore[call-overload]
                raise ValueError(f"memo key {arg} was never set")
            self.stack.append(self.memo[int(arg)])  # type: ignore[call-overload]
        elif name == "STACK_GLOBAL":
            self.pop(2)
            self.stack.append(0)
        elif name in ("REDUCE", "BUILD"):  # the result holds what it was given
            self.into_top(self.pop())
        elif name == "BINPERSID":
            self.stack.append(1 + self.pop()[0])
        else:  # scalars, GLOBAL
            self.stack.append(0)


def scan_pickle(data: bytes, path: str, *, what: str, allowed_opcodes: Iterable[str] = (),
                allowed_globals: Iterable[str] = (), max_opcodes: int | None = None) -> list[str]:
    """Check a pickle's opcodes without unpickling it.

    Args:
        data: the pickle.
        path: the file it comes from (for messages).
        what: which pickle this is, e.g. ``"the .d3 file"`` (for messages).
        allowed_opcodes: opcodes of :data:`CODE_OPCODES` admitted on top of
            :data:`DATA_OPCODES` (e.g. ``REDUCE`` for torch's state-dict pickle).
        allowed_globals: ``module.name`` globals ``GLOBAL``/``STACK_GLOBAL`` may name.
        max_opcodes: most opcodes (default :data:`MAX_PICKLE_OPCODES`).

    Returns:
        The globals it names, in order.

    Raises:
        UnsafePickleError: a code opcode that is not admitted, or a global not in the list.
        ArtifactError: not a pickle (unknown opcode, truncated), an opcode outside both sets
            (out-of-band buffers, bytearray), or more than ``max_opcodes`` opcodes.
    """
    ok_ops = DATA_OPCODES | (frozenset(allowed_opcodes) & CODE_OPCODES)
    ok_globals = frozenset(allowed_globals)
    shown = sorted(ok_globals) or [f"no globals: {what} is plain data (dict, str, bytes)"]
    limit = MAX_PICKLE_OPCODES if max_opcodes is None else max_opcodes
    memo: dict[int, str | None] = {}
    recent: list[str | None] = []  # what the last opcodes pushed, when it was a string
    names: list[str] = []
    depths = _Depths()
    count = 0
    try:
        for op, arg, pos in pickletools.genops(data):
            count += 1
            if count > limit:
                raise ArtifactError(path, f"{what} has more than {limit} pickle opcodes")
            name = op.name
            if name not in ok_ops:
                where = f"opcode {name} at byte {pos}"
                if name in ("GLOBAL", "INST"):
                    where = str(arg).replace(" ", ".", 1)
                elif name == "STACK_GLOBAL":
                    mod, attr = (recent[-2:] if len(recent) >= 2 else [None, None])
                    where = f"{mod}.{attr}" if mod and attr else where
                if name in CODE_OPCODES:
                    raise UnsafePickleError(path, f"{what}: {where}", shown)
                raise ArtifactError(path, f"{what} uses the unsupported pickle {where}")
            if name in ("GLOBAL", "STACK_GLOBAL"):
                full = (str(arg).replace(" ", ".", 1) if name == "GLOBAL"
                        else ".".join(str(s) for s in recent[-2:]) if len(recent) >= 2
                        and None not in recent[-2:] else "")
                if full not in ok_globals:
                    raise UnsafePickleError(path, f"{what}: {full or 'a computed global'}", shown)
                names.append(full)
            if name in _PUT_OPS and int(arg) > limit:  # type: ignore[call-overload]
                # the C unpickler sizes its memo array to twice the index: 9 bytes ->
                # LONG_BINPUT 0xFFFFFFFF -> a 64 GiB allocation
                raise ArtifactError(path, f"{what} stores memo index {arg} (more than its "
                                          f"{limit}-opcode bound)")
            depths.step(name, arg)
            if depths.stack and depths.stack[-1] > MAX_PICKLE_DEPTH:
                raise ArtifactError(path, f"{what} nests containers more than "
                                          f"{MAX_PICKLE_DEPTH} deep (at byte {pos})")
            if name in _STRING_OPS:
                recent.append(arg if isinstance(arg, str) else None)
            elif name in _GET_OPS:
                recent.append(memo.get(int(arg)))  # type: ignore[arg-type]
            elif name == "MEMOIZE":
                memo[len(memo)] = recent[-1] if recent else None
            elif name in _PUT_OPS:
                memo[int(arg)] = recent[-1] if recent else None  # type: ignore[arg-type]
            elif name not in ("FRAME", "PROTO"):
                recent.append(None)
            del recent[:-2]
    except (ValueError, EOFError) as exc:
        if isinstance(exc, (ArtifactError, UnsafePickleError)):
            raise
        raise ArtifactError(path, f"{what} is not a valid pickle: {exc}") from None
    return names
