# The docs site: `mkdocs build --strict` (the `docs` extra; tests/test_docs.py runs it), `mkdocs serve` to browse.
site_name: chained-env
site_description: >-
  A Gymnasium benchmark for fixed-time tracking of the disturbed chained-form nonholonomic system, with the paper's
  sliding-mode expert and SB3 training and comparison tooling
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    - scheme: default
      toggle: {icon: material/brightness-4, name: Dark mode}
    - scheme: slate
      toggle: {icon: material/brightness-7, name: Light mode}
markdown_extensions:
  - admonition
  - tables
  - toc: {permalink: true}
  - pymdownx.superfences
  - pymdownx.highlight
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_submodules: false
            members_order: source
            filters: ["!^_"]
            heading_level: 2
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Getting started: index.md
  - The environment: env.md
  - The experts: experts.md
  - Training: training.md
  - Datasets (Minari): datasets.md
  - Comparing: comparison.md
  - Results: results.md
  - Reproducibility: reproducibility.md
  - TorchRL and skrl: clients.md
  - More:
      - The implicit expert: implicit.md
      - Nonlinear MPC: nmpc.md
      - Precision from scratch: precision.md
      - Rendering: rendering.md
      - Speed: speed.md
  - Generated results:
      - Quick comparison: results/compare_quick.md
      - The paper's table: results/paper_table.md
      - Implicit expert targets: results/implicit_targets.md
      - DAgger seeds: results/precision_seeds.md
      - Reproducibility measurements: results/reproducibility.md
      - Speed measurements: results/speed.md
  - API reference: api.md
