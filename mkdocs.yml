# The docs site: `.venv/bin/mkdocs build --strict` (CI, .ci/run) or `.venv/bin/mkdocs serve` (docs/development.md).
site_name: Ajar
site_description: Shared-autonomy opening of unknown doors and drawers.
docs_dir: docs
site_dir: build/site  # ignored by git (build/)
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy

# Strict mode (--strict) turns every warning into a failure: a link to a page or anchor that does not exist, a page
# left out of the nav, an absolute link. MkDocs cannot tell a link outside docs/ from a broken one, so pages name
# files outside docs/ in code spans (`bench/results/x.md`), except the figures under bench/results/ that
# scripts/mkdocs_hooks.py copies into the site.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

hooks:
  - scripts/mkdocs_hooks.py

markdown_extensions:
  - admonition
  - toc:
      permalink: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          # Static collection (griffe reads the source): building the docs imports neither torch nor SAPIEN.
          paths: [.]
          options:
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true

nav:
  - Home: index.md
  - Architecture: architecture.md
  - The operator app: app.md
  - Opening in closed loop: opening.md
  - The mobile base: mobile-base.md
  - Force across scales: force.md
  - The estimator: estimator.md
  - The articulation-flow network: flow-network.md
  - Segmenting the click: segmentation.md
  - Objects from outside: objects.md
  - Episodes, faults and bad input: episodes.md
  - Seen live in Rerun and Foxglove: viewers.md
  - Determinism: determinism.md
  - Development: development.md
  - API reference:
      - Screw theory: api/screw.md
      - Estimation: api/estimation.md
      - Perception: api/perception.md
      - Control: api/control.md
      - Simulation: api/sim.md
