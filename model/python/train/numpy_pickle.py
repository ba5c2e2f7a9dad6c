"""Unpickling NumPy arrays and plain containers from files nobody vouches for (TOTO's datasets).

Only the globals NumPy's own pickles name are found, so nothing callable beyond them can run.
That is not enough on its own: NumPy's rebuilders trust their state, and a corrupted byte of an
honest file crashes the interpreter through them. Two were found by flipping bytes of the
fixtures (tests/data/toto): an object array whose item list is shorter than its shape, and a
dtype whose flags claim it holds objects. So the ndarray and dtype a pickle rebuilds are checked
stand-ins, and the scalar and buffer rebuilders take only checked dtypes.
"""
import _codecs
import collections
import pickle

import numpy as np
from numpy.core import multiarray, numeric


class UnsafePickleError(pickle.UnpicklingError):
    """A global outside the allowed set, or state NumPy would trust and should not."""


def _printable(text):
    """`text` with control characters escaped: a hostile name must not drive the terminal."""
    return str(text).encode("unicode_escape").decode("ascii")


class _PendingDType:
    """numpy.dtype(...) as a pickle rebuilds it: the dtype its arguments make, which the state
    that BUILD gives may change only in byte order."""

    def __init__(self, *args):
        try:
            self.dtype = np.dtype(*args)
        except (TypeError, ValueError) as e:
            raise UnsafePickleError(f"numpy.dtype{_printable(args)}: {e}") from None

    def __setstate__(self, state):
        fresh = self.dtype
        if not isinstance(state, tuple) or len(state) not in (8, 9) or state[0] not in (3, 4):
            raise UnsafePickleError(f"dtype {fresh}: its state is not NumPy's")
        byteorder, subarray, names, fields, elsize, alignment, flags = state[1:8]
        if (subarray, names, fields) != (None, None, None):
            raise UnsafePickleError("structured and subarray dtypes are not supported")
        flexible = fresh.kind in "USV"
        if (byteorder not in ("<", ">", "|", "=") or flags != fresh.flags or
                (flexible and (elsize, alignment) != (fresh.itemsize, fresh.alignment)) or
                (not flexible and (elsize, alignment) != (-1, -1))):
            raise UnsafePickleError(f"dtype {fresh}: its state disagrees with it")
        self.dtype = fresh.newbyteorder(byteorder) if byteorder in "<>" else fresh


def _dtype(value):
    if isinstance(value, _PendingDType):
        return value.dtype
    if isinstance(value, np.dtype):
        return value
    raise UnsafePickleError(f"expected a numpy.dtype, got {type(value).__name__}")


class _CheckedArray(np.ndarray):
    """What numpy.ndarray rebuilds to. NumPy's own __setstate__ checks the data of number
    arrays against the shape, but not the item list of object arrays."""

    def __setstate__(self, state):
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise UnsafePickleError("an ndarray's state is not NumPy's")
        shape, dtype, data = state[-4], _dtype(state[-3]), state[-1]
        if not isinstance(shape, tuple) or not all(
                isinstance(d, int) and 0 <= d < 2 ** 62 for d in shape):
            raise UnsafePickleError(f"an ndarray's shape {_printable(shape)} is not a size tuple")
        if dtype.hasobject and (not isinstance(data, list) or
                                len(data) != int(np.prod(shape, dtype=np.int64))):
            raise UnsafePickleError(f"an object array of shape {list(shape)} without as many items")
        super().__setstate__(state[:-3] + (dtype,) + state[-2:])


def _scalar(dtype, data=None):
    dtype = _dtype(dtype)
    if not dtype.hasobject and (not isinstance(data, bytes) or len(data) != dtype.itemsize):
        raise UnsafePickleError(f"a {dtype} scalar needs {dtype.itemsize} bytes")
    return multiarray.scalar(dtype, data)


# Two rebuilders would allocate whatever a few bytes of pickle ask for: bytes(n) (n zero bytes)
# and _reconstruct with a large shape. NumPy's and Python's own pickles never call them so:
# _reconstruct makes the empty (0,) array that the ndarray's state then fills, and bytes takes
# nothing (an empty bytes object) or the latin-1 text and encoding that protocol 2 writes.
def _reconstruct(subtype, shape, dtype_code):
    if shape != (0,):
        raise UnsafePickleError(f"numpy's _reconstruct of shape {_printable(shape)}: NumPy's "
                                "pickles rebuild an empty (0,) array and fill it")
    return multiarray._reconstruct(subtype, shape, dtype_code)


def _bytes(*args):
    if args and not (len(args) == 2 and all(isinstance(a, str) for a in args)):
        raise UnsafePickleError(f"bytes{_printable(args)[:60]}: only bytes() and bytes(text, "
                                "encoding) rebuild bytes; a size would allocate it")
    return bytes(*args)


def _frombuffer(buffer, dtype, shape, order):
    return numeric._frombuffer(buffer, _dtype(dtype), shape, order)


# What NumPy's pickles name under protocols 2 to 5, and plain containers. _codecs.encode and
# bytes rebuild bytes objects from latin-1 text (protocol 2); neither runs anything.
_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy", "ndarray"): _CheckedArray,
    ("numpy", "dtype"): _PendingDType,
    ("numpy.core.multiarray", "scalar"): _scalar,
    ("numpy.core.numeric", "_frombuffer"): _frombuffer,
    ("builtins", "list"): list,
    ("builtins", "dict"): dict,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("_codecs", "encode"): _codecs.encode,
    ("builtins", "bytes"): _bytes,
    ("__builtin__", "bytes"): _bytes,
}


class ArraysOnlyUnpickler(pickle.Unpickler):
    """numpy arrays, scalars and plain containers: what TOTO's pickles hold, nothing callable."""

    def find_class(self, module, name):
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise UnsafePickleError(f"refusing to unpickle {_printable(module)}."
                                    f"{_printable(name)}: only numpy arrays are allowed") from None


def load(file):
    """The object pickled in the binary file object `file`."""
    return ArraysOnlyUnpickler(file).load()
