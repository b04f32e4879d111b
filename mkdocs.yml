# The documentation site: a guide (docs/index.md and the topic pages) and an API reference
# generated from the docstrings by mkdocstrings.  Build: `mkdocs build --strict`
# (pip install ".[docs]"); tests/test_docs_build.py builds it the same way.
site_name: dsmc-pin
site_description: Fault-tolerant adaptive dynamic sliding-mode control of robot arms, on Pinocchio
repo_name: dsmc-pin
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight

plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            merge_init_into_class: true

nav:
  - Guide: index.md
  - Topics:
      - The paper's two-link arm: two_link_arm.md
      - Corrections to the paper: corrections.md
      - Fault diagnosis and accommodation: diagnosis.md
      - Free-floating base: floating_base.md
      - Fault campaigns: campaigns.md
      - Replays: replay.md
      - Performance: performance.md
      - Scenario and campaign files: file_formats.md
  - API reference:
      - Arms and models: api/arms.md
      - Controllers: api/controllers.md
      - The closed loop: api/closed_loop.md
      - Results, scenarios, plots: api/results.md
      - Campaigns: api/campaigns.md
      - Replays (meshcat): api/viz.md
      - Errors, files, command line: api/infrastructure.md
