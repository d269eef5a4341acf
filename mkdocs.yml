site_name: torchrl-falcon
site_description: TD-FALCON, the self-organizing fusion-ART network that learns by temporal differences, as a TorchRL citizen
docs_dir: docs
exclude_docs: |
  _hooks/
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Tutorials:
      - FALCON in your own TorchRL loop: tutorials/torchrl_loop.md
      - "The minefield: FALCON vs DQN": tutorials/minefield_falcon_vs_dqn.md
  - Guides:
      - Architecture: architecture.md
      - The minefield: minefield.md
      - Training: training.md
      - Your env: your_env.md
      - Extending FALCON: extending.md
      - Baselines: baselines.md
  - Results:
      - Reproduction and tuning: results.md
      - FALCON vs DQN: comparison.md
      - Notes on the comparison: comparison_notes.md
      - Gym benchmarks: benchmarks.md
      - Notes on the benchmarks: benchmarks_notes.md
      - Performance: performance.md
  - API reference:
      - Networks (FusionART, TDFalcon): api/networks.md
      - TorchRL modules: api/torchrl.md
      - TD rules: api/rules.md
      - Exploration: api/exploration.md
      - Minefield envs: api/envs.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/_hooks/sphinx_roles.py:SphinxRoles
            show_source: false
            show_root_heading: true
            show_signature_annotations: true
            separate_signature: true
            docstring_style: google
            members_order: source
            filters: ["!^_"]
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true
validation:
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
  omitted_files: warn
