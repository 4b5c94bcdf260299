site_name: torchlip
site_description: Speech-driven lip motion with multi-stream trajectory HMMs, in PyTorch
docs_dir: docs
# a broken link, anchor or docstring reference is a warning, and `mkdocs build --strict` (CI) fails on it
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Recipes and data layouts: recipes.md
  - Model kinds: models.md
  - Several speakers and adaptation: speakers.md
  - Real English speech: recognition.md
  - Animation and exports: animation.md
  - Your own avatar: avatars.md
  - Weights for engines: engines.md
  - Streaming synthesis: streaming.md
  - Live lip sync (serve, live): serving.md
  - Evaluation: evaluation.md
  - Results: results.md
  - Study results: studies.md
  - The tensor library: library.md
  - Distributed training: distributed.md
  - Benchmarks: benchmarks.md
  - Package layout: layout.md
  - API reference: api.md
  - Changelog: changelog.md

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      # benchmarks/README.md and CHANGELOG.md are included from the repository root; a missing file fails
      base_path: [!relative $config_dir]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            # the docstrings document several parameters on one line ("means, precisions: ...") and leave
            # types to the signatures
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            heading_level: 2
            members_order: source
            show_source: false
            show_submodules: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
