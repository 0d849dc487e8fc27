site_name: corrigible
site_description: Learn what a person wants from physical corrections; diagnose and repair the robot's features.
strict: true
docs_dir: docs
exclude_docs: |
  hooks/
  examples/*.py
  example.py
theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
hooks:
  - docs/hooks/scenario_reference.py
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          # Static analysis of the sources in python/; the native module is read
          # from its stub python/corrigible/_core.pyi.
          paths: [python]
          options:
            # Never import: a compiled _core next to the stub (maturin develop) would
            # otherwise be inspected instead of the stub, and lose its classes.
            allow_inspection: false
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The method: method.md
  - Your own arm and task: own-arm.md
  - Worked example: example.md
  - Scenario reference: scenarios.md
  - API reference:
      - corrigible: api/corrigible.md
      - The native core (corrigible._core): api/core.md
      - The loop and Algorithm 2: api/loop.md
  - Benchmarks: benchmarks.md
  - Evaluation results: results.md
