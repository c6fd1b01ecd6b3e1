site_name: ptsf_torch
site_description: Learning-based prescribed-time safety (GP + control barrier functions) in PyTorch
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
hooks:
  - docs/hooks.py          # writes reference/config.md from conf/ (the config reference)
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            show_root_heading: true
            heading_level: 3
            docstring_style: sphinx
            merge_init_into_class: true
            show_if_no_docstring: false
            filters: ["!^_"]
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - How-to guides:
      - Your own robot, barrier, uncertainty, nominal law, model: guides/own-parts.md
      - Sweeps and Slurm: guides/sweeps.md
      - Fine-tuning the kernel: guides/finetuning.md
      - Training data from robot logs: logs.md
      - MuJoCo as the plant, learned from its logs: guides/mujoco.md
      - Export and deployment: exported_controller.md
      - Plot a saved run: guides/plotting.md
  - Paper reproduction: paper.md
  - Performance: performance.md
  - Reproducibility: reproducibility.md
  - Reference:
      - Python API: reference/api.md
      - Configuration: reference/config.md
  - Contributing: contributing.md
  - Development log: history.md
exclude_docs: |
  hooks.py
