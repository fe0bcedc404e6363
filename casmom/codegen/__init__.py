"""C export of a moment system (``export``), the hand-written files around it (``templates``),
and the one helper that compiles CasADi-generated C and caches it on disk (``compiler``).
"""

from __future__ import annotations

from .compiler import CompileError as CompileError
from .compiler import CompilerNotFoundError as CompilerNotFoundError
from .export import ExportResult as ExportResult
from .export import c_identifier as c_identifier
from .export import export_c as export_c
from .export import export_model as export_model
from .export import exported_functions as exported_functions

__all__ = ['ExportResult', 'export_c', 'export_model', 'exported_functions', 'c_identifier', 'CompileError', 'CompilerNotFoundError']
