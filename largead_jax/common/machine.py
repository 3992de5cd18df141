"""What machine computed a result: XLA compiles CPU programs for the host's instruction set, so
one seed's 800-step pretraining gives different numbers on different CPUs (docs/results/ablation.md:
the step-80 loss of one run moved in the third digit between two machines, and again on one machine
with XLA capped at AVX2). Result files record this, so that runs compared by seed can be told
apart by machine."""
from __future__ import annotations

import os
import platform
import re
from pathlib import Path

# the widest x86 vector extension the host has, widest first (what XLA's CPU code generation uses
# unless --xla_cpu_max_isa caps it)
_ISAS = ("avx512f", "avx2", "avx", "sse4_2")


def cpu_info(text: str) -> tuple[str, str]:
    """(model name, widest vector extension) from the text of /proc/cpuinfo; ("", "") if absent."""
    model = re.search(r"^model name\s*:\s*(.+)$", text, re.M)
    flags = re.search(r"^flags\s*:\s*(.+)$", text, re.M)
    have = set(flags.group(1).split()) if flags else set()
    return (model.group(1).strip() if model else "", next((i for i in _ISAS if i in have), ""))


def isa_cap(xla_flags: str) -> str:
    """The value of --xla_cpu_max_isa in an XLA_FLAGS string; "" when not capped."""
    m = re.search(r"--xla_cpu_max_isa=(\S+)", xla_flags)
    return m.group(1) if m else ""


def machine() -> dict:
    """This process's machine: CPU model and widest vector extension, XLA's ISA cap, the JAX
    backend and the jax / jaxlib versions."""
    import jax
    import jaxlib

    p = Path("/proc/cpuinfo")
    model, isa = cpu_info(p.read_text()) if p.exists() else ("", "")
    return {"cpu": model or platform.processor() or platform.machine(), "isa": isa,
            "isa_cap": isa_cap(os.environ.get("XLA_FLAGS", "")), "backend": jax.default_backend(),
            "jax": jax.__version__, "jaxlib": jaxlib.__version__}


def describe(m: dict | None) -> str:
    """One line for a machine record; "not recorded" for result files older than the record."""
    if not m:
        return "not recorded"
    cap = f", XLA capped at {m['isa_cap']}" if m.get("isa_cap") else ""
    return f"{m['cpu']} ({m['isa'] or 'isa unknown'}{cap}; {m['backend']}, jax {m['jax']}, jaxlib {m['jaxlib']})"
