"""The header every benchmark result file starts with (``fem_slip.io.stamp``),
importable by the scripts beside this one as ``from stamp import stamp``."""
from fem_slip.io.stamp import stamp

__all__ = ["stamp"]
