#!/usr/bin/env python3
"""Writes the torch-checkpoint fixtures of crates/magvlaq-model/tests/pickle_guard.rs.

Hostile checkpoints (issue 18): pickles whose objects would run code under torch.load or
plain pickle.load (os.system, eval, subprocess.Popen, an arbitrary class instance), next
to a well-formed state dict. They are written with the standard library only (no torch):
a few stand-ins carry torch's module names, so the pickle holds exactly the GLOBAL
opcodes torch.save writes, and the zip layout is torch's (archive/data.pkl,
archive/data/<key>, archive/version, archive/byteorder).

Every command a hostile pickle would run only creates the marker file MARKER; the tests
assert it never appears.

    python3 tools/make_pickle_fixtures.py crates/magvlaq-model/tests/fixtures/pickles
"""

import builtins
import collections
import io
import os
import pickle
import struct
import subprocess
import sys
import types
import zipfile

MARKER = "/tmp/magvlaq-pickle-code-ran"

# Stand-ins named like torch's, so pickle writes `torch FloatStorage` and
# `torch._utils _rebuild_tensor_v2` as torch.save does.
torch = types.ModuleType("torch")
torch_utils = types.ModuleType("torch._utils")


class FloatStorage:
    pass


FloatStorage.__module__ = "torch"
FloatStorage.__qualname__ = "FloatStorage"
torch.FloatStorage = FloatStorage


def _rebuild_tensor_v2(*args):
    raise RuntimeError("never called")


_rebuild_tensor_v2.__module__ = "torch._utils"
torch_utils._rebuild_tensor_v2 = _rebuild_tensor_v2
sys.modules["torch"] = torch
sys.modules["torch._utils"] = torch_utils


class Storage:
    """A storage entry: persistent id ('storage', FloatStorage, key, 'cpu', numel)."""

    def __init__(self, key, values):
        self.key, self.values = key, values


class Tensor:
    """A contiguous float32 tensor over one storage."""

    def __init__(self, storage, shape):
        self.storage, self.shape = storage, tuple(shape)

    def __reduce__(self):
        stride, acc = [], 1
        for d in reversed(self.shape):
            stride.insert(0, acc)
            acc *= d
        return (_rebuild_tensor_v2, (self.storage, 0, self.shape, tuple(stride), False, collections.OrderedDict()))


class Call:
    """An object that pickles as `fn(*args)`: what a hostile checkpoint holds."""

    def __init__(self, fn, args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return (self.fn, self.args)


class Config:
    """A plain class instance (pickled as __main__.Config with its __dict__)."""

    def __init__(self):
        self.lr = 0.1


class TorchPickler(pickle.Pickler):
    def persistent_id(self, obj):
        if isinstance(obj, Storage):
            return ("storage", FloatStorage, obj.key, "cpu", len(obj.values))
        return None


def storages(obj, out):
    if isinstance(obj, Storage):
        out[obj.key] = obj
    elif isinstance(obj, Tensor):
        storages(obj.storage, out)
    elif isinstance(obj, dict):
        for v in obj.values():
            storages(v, out)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            storages(v, out)
    return out


def write_checkpoint(path, obj):
    buf = io.BytesIO()
    TorchPickler(buf, protocol=2).dump(obj)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr("archive/data.pkl", buf.getvalue())
        z.writestr("archive/byteorder", "little")
        for key, s in storages(obj, {}).items():
            z.writestr(f"archive/data/{key}", struct.pack(f"<{len(s.values)}f", *s.values))
        z.writestr("archive/version", "3\n")


def main(out_dir):
    os.makedirs(out_dir, exist_ok=True)
    weight = lambda: Tensor(Storage("0", [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]), (2, 3))
    touch = f"touch {MARKER}"
    cases = {
        # A clean state dict with plain values beside the tensor: must load.
        "plain.pth": collections.OrderedDict(
            [("weight", weight()), ("epoch", 3), ("note", "ok"), ("lrs", [0.1, 0.01]), ("none", None)]
        ),
        # A state dict with a shell command beside the weights.
        "os_system.pth": {"weight": weight(), "hook": Call(os.system, (touch,))},
        # The whole checkpoint is a call to eval.
        "eval.pth": Call(builtins.eval, (f"__import__('os').system('{touch}')",)),
        # A subprocess nested inside the weights' own dict (under "state_dict").
        "popen.pth": {"state_dict": {"weight": weight(), "extra": Call(subprocess.Popen, (["touch", MARKER],))}},
        # A class instance: no code runs in magvlaq, but it is not a state dict.
        "instance.pth": {"weight": weight(), "config": Config()},
    }
    for name, obj in cases.items():
        write_checkpoint(os.path.join(out_dir, name), obj)
        print(f"wrote {name}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "crates/magvlaq-model/tests/fixtures/pickles")
