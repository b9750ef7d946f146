"""Writes a small PyTorch-format checkpoint (zip, protocol-2 pickle, one float storage) for the
checkpoint_import fuzz seeds, without PyTorch: the pickle names torch's rebuild function and
storage class the way torch.save does. Output: fuzz/make_pth_seed.out (make_seeds picks it up).

    python3 fuzz/make_pth_seed.py && cargo run --manifest-path fuzz/Cargo.toml --bin make_seeds
"""
import collections, io, os, pickle, struct, sys, types, zipfile

torch = types.ModuleType("torch"); utils = types.ModuleType("torch._utils")
sys.modules["torch"] = torch; sys.modules["torch._utils"] = utils

def _rebuild_tensor_v2(*args):
    raise RuntimeError("never called")
_rebuild_tensor_v2.__module__ = "torch._utils"
utils._rebuild_tensor_v2 = _rebuild_tensor_v2

class FloatStorage:
    pass
FloatStorage.__module__ = "torch"
torch.FloatStorage = FloatStorage

class Storage:
    def __init__(self, key, numel):
        self.key, self.numel = key, numel

class Tensor:
    def __init__(self, storage, shape):
        self.storage, self.shape = storage, shape
    def __reduce__(self):
        stride, acc = [], 1
        for d in reversed(self.shape):
            stride.insert(0, acc); acc *= d
        return (_rebuild_tensor_v2, (self.storage, 0, tuple(self.shape), tuple(stride), False,
                                     collections.OrderedDict()))

class Pickler(pickle.Pickler):
    def persistent_id(self, obj):
        if isinstance(obj, Storage):
            return ("storage", FloatStorage, obj.key, "cpu", obj.numel)
        return None

values = [0.5, -0.25, 1.0, 2.0, 3.0]
weights = Storage("0", 4); alpha = Storage("1", 1)
state = collections.OrderedDict([
    ("backbone.encoder1_1.KPConv.weights", Tensor(weights, [2, 1, 2])),
    ("optimal_transport.alpha", Tensor(alpha, [])),
])
buf = io.BytesIO(); Pickler(buf, protocol=2).dump(state)
out = os.path.join(os.path.dirname(os.path.abspath(__file__)), "make_pth_seed.out")
with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
    z.writestr("archive/data.pkl", buf.getvalue())
    z.writestr("archive/data/0", struct.pack("<4f", *values[:4]))
    z.writestr("archive/data/1", struct.pack("<f", values[4]))
    z.writestr("archive/version", "3\n")
print(out)
