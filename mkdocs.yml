# The documentation site: `python -m pip install -e '.[docs]' && mkdocs build --strict`
# (or `mkdocs serve` for a live preview). tests/test_docs.py runs the strict build.
site_name: casmom
site_description: Moment equations of stochastic differential equations from CasADi expressions, integrated with CVODES
docs_dir: docs
strict: true

theme:
  name: material
  # system fonts: Material's default loads Roboto from a font CDN, and the site must read
  # the same offline (tests/test_browser.py fails on any request that leaves the site)
  font: false
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy

nav:
  - Home: index.md
  - Getting started: getting_started.md
  - Theory: theory.md
  - How to choose a closure: choosing_a_closure.md
  - The error estimate on every solve: error_estimate.md
  - Tutorials:
      - The rigid body (the paper's first study): rigid_body.md
      - Two-body angular momentum and its bounds: two_body.md
      - Parameter sweeps and sensitivities: sweeps.md
      - Robust design (moments inside an optimizer): robust_design.md
      - Monte Carlo validation: montecarlo.md
      - C export: c_export.md
      - Cumulant closures of higher order: cumulant.md
      - Reaction networks (CME, CLE, SSA, FSP): reactions.md
      - A bistable network against its exact distribution: bistable.md
      - Coordinates in which the distribution stays Gaussian: coordinates.md
      - Gaussian mixtures: mixture.md
  - API reference:
      - casmom: api/index.md
      - casmom.sde: api/sde.md
      - casmom.generator: api/generator.md
      - casmom.closures: api/closures.md
      - casmom.moments: api/moments.md
      - casmom.algebra: api/algebra.md
      - casmom.mixture: api/mixture.md
      - casmom.moments.invariants: api/invariants.md
      - casmom.propagate: api/propagate.md
      - casmom.solver: api/solver.md
      - casmom.realizability: api/realizability.md
      - casmom.failure: api/failure.md
      - casmom.estimate: api/estimate.md
      - casmom.solution: api/solution.md
      - casmom.montecarlo: api/montecarlo.md
      - casmom.progress: api/progress.md
      - casmom.validate: api/validate.md
      - casmom.sweep: api/sweep.md
      - casmom.design: api/design.md
      - casmom.codegen: api/codegen.md
      - casmom.bounds: api/bounds.md
      - casmom.models: api/models.md
      - casmom.transform: api/coordinates.md
      - casmom.reactions: api/reactions.md
      - casmom.plot: api/plot.md
      - casmom.checks: api/checks.md
      - casmom.status: api/status.md
      - casmom.files, casmom.versions: api/files.md
  - Errata: errata.md
  - casmom and the peers: peers.md
  - Conventions: conventions.md
  - Benchmarks: benchmarks.md
  - This site, for its maintainers: maintainers.md

# docs/figures/closure_convergence.md is a data table that examples/closure_convergence.py
# writes beside its figure; it is linked from no page and not part of the site.
exclude_docs: |
  figures/*.md
  hooks/

# Math: pymdownx.arithmatex (generic mode) leaves \( \) / \[ \] in arithmatex elements and
# KaTeX typesets them in the browser, from the copy casmom ships (casmom/studies/katex/, put
# into the site by the hook below): the site renders its equations with no network.
hooks:
  - docs/hooks/katex.py
  # the landing page's figure, written by the page's own example when the site is built
  - docs/hooks/landing.py
  # wide tables: no right-hand table of contents on their pages, smaller type
  - docs/hooks/tables.py

extra_javascript:
  - assets/katex/katex.min.js
  - assets/katex/render.js

extra_css:
  - assets/katex/katex.min.css
  - stylesheets/extra.css

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            # reStructuredText roles left in docstrings render as Markdown code
            extensions:
              - docs/hooks/rst_roles.py
            docstring_style: numpy
            docstring_section_style: list
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            # signatures wrapped by a formatter (ruff, pinned in the docs extra) at this width
            line_length: 80
            docstring_options:
              ignore_init_summary: true
            show_if_no_docstring: false
            annotations_path: brief

markdown_extensions:
  - tables
  - admonition
  - attr_list
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.arithmatex:
      generic: true
