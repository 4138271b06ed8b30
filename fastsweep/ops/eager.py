"""What every op's thin eager path shares with the others.

Plain eager calls reach the kernels through a small ``torch.autograd.Function`` instead of the
registered ``torch.library`` op: custom_op's Python dispatch costs more host time than the
kernels take at the paper's batch-1 sizes (bench/RESULTS.md, run 6). Anything that traces or
transforms must still see the registered op, which it knows how to handle.
"""

from __future__ import annotations

import torch


def plain_eager(*tensors) -> bool:
    """True when the call may skip the registered op: every tensor a plain ``torch.Tensor``, and
    no torch.compile, make_fx/FakeTensor, vmap/grad transform or dispatch mode active.

    ``None`` entries are ignored; lists and tuples of tensors are looked into.
    """
    for t in tensors:
        if t is None:
            continue
        if isinstance(t, (list, tuple)):
            if not plain_eager(*t):
                return False
        elif type(t) is not torch.Tensor:
            return False
    return (not torch.compiler.is_compiling()
            and torch._C._len_torch_dispatch_stack() == 0
            and not torch._C._are_functorch_transforms_active())
