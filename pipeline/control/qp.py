"""proxsuite, loaded so that one QP gives one answer: its portable build, not its AVX2 or AVX-512 one.

proxsuite ships three builds of its solver and picks the widest the CPU runs. The vectorised builds' sums start
wherever the solver's workspace happens to be aligned, so the same QP, solved by two ``proxqp.dense.QP``
instances, can differ in the last bits: measured on an AVX-512 machine, six fresh instances replaying one
controller's first three IK steps gave two different answers, alternating, under both the AVX2 and the AVX-512
build, and one answer under the portable build. Those last bits grew through contact into 0.01 deg of axis
error and a different peak force between two runs of the same trial (docs/determinism.md).

:data:`proxsuite` is the package with its portable build loaded. It must be imported before anything else
imports proxsuite: the builds register the same types, so only one can be loaded in a process.
"""

from __future__ import annotations

import logging
import sys
import types

log = logging.getLogger("ajar.qp")
PORTABLE = "proxsuite.proxsuite_pywrap"
"""The build that every x86-64 CPU runs and that sums in a fixed order."""


def _load_portable():
    """Import proxsuite with its CPU check answering "no AVX", so its __init__ loads :data:`PORTABLE`."""
    loaded = sys.modules.get("proxsuite")
    if loaded is None:
        check = types.ModuleType("proxsuite.instructionset")
        check.has_AVX512F = check.has_AVX2 = lambda: False
        sys.modules["proxsuite.instructionset"] = check
        try:
            import proxsuite as loaded
        finally:  # the real module (if anyone wants it) is importable again
            del sys.modules["proxsuite.instructionset"]
    build = getattr(getattr(loaded, "_submodule", None), "__name__", None)
    if build != PORTABLE:
        log.warning(
            "proxsuite was imported before pipeline.control.qp and runs its %s build: IK solutions may differ in "
            "their last bits from run to run; import pipeline.control first for reproducible trials",
            build,
        )
    return loaded


proxsuite = _load_portable()
