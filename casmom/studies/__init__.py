"""The paper's two case studies, end to end, as library functions (the CLI's ``study`` and
``paper`` commands and the examples call these)."""

from __future__ import annotations

from .paper import paper as paper
from .rigid_body import rigid_body_study as rigid_body_study
from .two_body import two_body_study as two_body_study
