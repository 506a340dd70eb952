"""Saving and loading designs without pickle: JSON, or a NumPy archive with ``allow_pickle=False``."""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import MISSING, fields
from pathlib import Path

import numpy as np

from .._checks import InputError, as_int
from ..model import Dimensions


class PersistentDesign(Dimensions):
    """Mixin for frozen dataclass designs: read-only arrays, ``to_dict``/``from_dict``, ``save``/``load``.

    Subclasses set ``FORMAT`` (a document tag), ``SCALAR_FIELDS`` (fields kept as they are) and
    ``JSON_FIELDS`` (dict fields stored as JSON text in ``.npz``), and may restore array shapes
    in ``_fix_shapes``.
    """

    FORMAT = ""
    SCALAR_FIELDS: tuple = ()
    JSON_FIELDS: tuple = ()
    ROW_FIELDS: dict = {"state_rows": "n", "input_rows": "m"}   # 2-D row tables and their width

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                v.setflags(write=False)

    @property
    def signals(self) -> dict:
        """``dt`` (s) and the signal names of the system the design was made for, where it had them (see
        :attr:`stochmpc.model.LinearSystem.signals`); empty otherwise. Saved and loaded with the design."""
        return dict(self.__dict__.get("_signals", {}))

    def with_signals(self, signals: dict):
        """Attach ``signals`` (what :attr:`LinearSystem.signals` gives), checked against the design's sizes; returns
        the design. They are no field: they change no computation and no comparison of designs."""
        from ..model import LinearSystem

        if signals:
            C = np.zeros((len(signals["output_names"]), self.n)) if signals.get("output_names") else None
            checked = LinearSystem(np.zeros((self.n, self.n)), np.zeros((self.n, self.m)), C=C, **signals).signals
            object.__setattr__(self, "_signals", checked)
        return self

    def to_dict(self) -> dict:
        out = {f.name: (getattr(self, f.name).tolist() if isinstance(getattr(self, f.name), np.ndarray)
                        else getattr(self, f.name)) for f in fields(self)}
        out["format"] = self.FORMAT
        if self.signals:
            out["signals"] = self.signals          # only where given: designs without names save as before
        return out

    @classmethod
    def _fix_shapes(cls, kwargs: dict) -> None:
        """Restore shapes that JSON loses (empty 2-D row tables)."""
        width = {"n": len(kwargs["A"]), "m": np.shape(kwargs["B"])[1]}
        for name, dim in cls.ROW_FIELDS.items():
            kwargs[name] = kwargs[name].reshape(-1, width[dim])

    @classmethod
    def from_dict(cls, data: dict):
        """The design a :meth:`to_dict` document describes, checked: every field present, arrays of numbers without
        NaN, the plant's and the gain's shapes consistent, N a positive whole number (a document edited by hand or
        cut short is refused naming its field, not stepped into a wrong answer)."""
        if not isinstance(data, dict):
            raise InputError("design", f"must be a table (a {cls.FORMAT} document), got {type(data).__name__}")
        if data.get("format") != cls.FORMAT:
            raise InputError("design", f"not a {cls.FORMAT} document")
        kwargs = {}
        for f in fields(cls):
            if f.name not in data and f.default is MISSING and f.default_factory is MISSING:
                raise InputError(f"design.{f.name}", "is missing")
            v = data.get(f.name)
            if v is None or f.name in cls.SCALAR_FIELDS:
                kwargs[f.name] = v
                continue
            try:
                arr = np.array(v, dtype=float)
            except (TypeError, ValueError):
                raise InputError(f"design.{f.name}", "must be an array of numbers") from None
            if np.isnan(arr).any():
                raise InputError(f"design.{f.name}", "must not contain NaN")
            kwargs[f.name] = arr
        if "N" in kwargs:
            kwargs["N"] = as_int("design.N", kwargs["N"], minimum=1)
        known = getattr(cls, "KNOWN_VARIANTS", ())
        if known and kwargs.get("variant") not in known:
            raise InputError("design.variant", f"must be one of {', '.join(known)}, got {kwargs.get('variant')!r}")
        try:
            cls._fix_shapes(kwargs)
        except (ValueError, TypeError, IndexError, KeyError):
            raise InputError("design", "its arrays do not have the shapes of one design (A, B and the row tables)") \
                from None
        _check_plant_shapes(kwargs)
        signals = data.get("signals")
        if signals is not None and not isinstance(signals, dict):
            raise InputError("design.signals", "must be a table of dt and signal names")
        return checked_build(cls.FORMAT, lambda: cls(**kwargs)).with_signals(signals or {})

    def save(self, path) -> None:
        """Write JSON (``.json``) or a NumPy archive (``.npz``, no pickled objects); the directory is made."""
        path = _file_path(path)
        data = self.to_dict()
        if path.suffix != ".npz":
            write_json_document(path, data)
            return
        text = self.JSON_FIELDS + (("signals",) if "signals" in data else ())
        arrays = {k: np.asarray(v) for k, v in data.items() if k not in text and v is not None}
        for k in text:
            arrays[k] = np.asarray(json.dumps(data.get(k)))
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(path, **arrays)
        except OSError as err:
            raise _write_error(path, err) from None

    @classmethod
    def load(cls, path):
        """The design saved at ``path`` (``.npz`` or JSON); a file that is missing, cut short or not a design of this
        kind is refused naming ``path`` (or the field at fault)."""
        path = _file_path(path)
        if path.suffix != ".npz":
            return cls.from_dict(read_json_document(path, cls.FORMAT))
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k].tolist() for k in z.files}
            for k in cls.JSON_FIELDS + ("signals",):
                data[k] = json.loads(data[k]) if k in data else None
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as err:
            raise _read_error(path, cls.FORMAT, err) from None
        return cls.from_dict(data)


def _check_plant_shapes(kwargs: dict) -> None:
    """A, B (and K where the design has one) of one plant: A n x n, B n x m, K m x n."""
    A, B, K = kwargs.get("A"), kwargs.get("B"), kwargs.get("K")
    if A is None or B is None:
        return
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise InputError("design.A", f"must be square, has shape {A.shape}")
    if B.ndim != 2 or B.shape[0] != A.shape[0]:
        raise InputError("design.B", f"must have {A.shape[0]} rows like A, has shape {B.shape}")
    if isinstance(K, np.ndarray) and K.shape != (B.shape[1], A.shape[0]):
        raise InputError("design.K", f"must be {B.shape[1]}x{A.shape[0]} (inputs x states), has shape {K.shape}")



def _file_path(path) -> Path:
    if not isinstance(path, (str, os.PathLike)):
        raise InputError("path", f"must be a file path, got {type(path).__name__}")
    return Path(path)


def _read_error(path: Path, what: str, err: Exception) -> InputError:
    reason = err.strerror if isinstance(err, OSError) and err.strerror else str(err) or type(err).__name__
    return InputError("path", f"cannot read a {what} design from {path} ({reason})")


def _write_error(path: Path, err: OSError) -> InputError:
    return InputError("path", f"cannot write {path} ({err.strerror or err})")


def read_json_document(path, what: str):
    """The JSON document at ``path``; a missing, unreadable or cut-short file is refused naming ``path`` (what it
    holds is the ``from_dict`` of its design kind to check)."""
    path = _file_path(path)
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise _read_error(path, what, err) from None


def write_json_document(path, data: dict) -> None:
    """``data`` as JSON at ``path`` (its directory made); an unwritable path is refused naming ``path``."""
    path = _file_path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(data))
    except OSError as err:
        raise _write_error(path, err) from None


def checked_build(what: str, build):
    """``build()`` for a design read from a document: a missing key or a value of the wrong kind is refused as
    an inconsistent document (the fields' own checks name themselves)."""
    try:
        return build()
    except InputError:
        raise
    except KeyError as err:
        raise InputError(f"design.{err.args[0]}", "is missing") from None
    except (TypeError, ValueError, AttributeError, IndexError) as err:
        raise InputError("design", f"not a consistent {what} document ({err})") from None
