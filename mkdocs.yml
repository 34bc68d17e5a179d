# The documentation site: `bash run.sh docs` builds it (mkdocs build --strict) into out/docs/site.
site_name: torchspline
site_description: Cumulative B-spline trajectories on Lie groups for PyTorch, with O(k) derivatives and analytic backward passes
docs_dir: docs
site_dir: out/docs/site
use_directory_urls: false
theme:
  name: readthedocs
  navigation_depth: 3
  highlightjs: false

nav:
  - Home: index.md
  - Conventions: conventions.md
  - Guide:
      - Evaluating splines: usage.md
      - Gradients and training: gradients.md
      - Estimation: estimation.md
      - Calibrate your rig: calibration.md
      - Learning pipelines: learning.md
      - Priors, integrals and fitting: priors.md
      - Online use: online.md
      - Data formats and metrics: formats.md
  - Numerics and errors: numerics.md
  - Reliability: reliability.md
  - Performance and benchmarks: benchmarks.md
  - Derivations: derivations.md
  - Architecture: architecture.md
  - API reference:
      - Lie groups: api/lie.md
      - Splines: api/splines.md
      - Kinds, grid and kernels: api/internals.md
      - Estimation: api/estimation.md
      - Cameras and targets: api/cameras.md
      - Calibration: api/calibration.md
      - Priors and fitting: api/priors.md
      - Layers and kinematics: api/layers.md
      - Formats and metrics: api/io.md
      - Basis, times and checks: api/utilities.md

exclude_docs: |
  hooks/

hooks:
  - docs/hooks/repository_links.py
  - docs/hooks/math.py

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  not_found: warn
  anchors: warn

markdown_extensions:
  - toc:
      permalink: true
  - admonition
  - tables
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences

extra_css:
  - css/extra.css

# Formulas are MathML (docs/hooks/math.py); MathJax, where it can be loaded, typesets them more finely.
extra_javascript:
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/hooks/griffe_roles.py:SphinxRoles
            docstring_style: google
            docstring_options:
              # Types come from the signatures; some docstrings document two parameters in one entry
              # ("t_start, t_end: ..."), which griffe would report as unknown parameters.
              warn_missing_types: false
              warn_unknown_params: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_signature_annotations: false
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            merge_init_into_class: true
            show_if_no_docstring: false
