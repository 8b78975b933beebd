# The API reference, generated from the docstrings: `mkdocs build --strict` (CI runs it,
# warnings are errors). Install: pip install -e ".[docs]".
site_name: disc_modules
site_description: DISC hypernetworks as TorchRL / TensorDict components
repo_url: https://github.com/disc-modules/disc_modules
docs_dir: docs
site_dir: site
strict: true
validation:
  # The guides link into the repository (results/, recipes/), outside docs/: valid on
  # GitHub, unknown to mkdocs. tests/test_docs.py checks that every such link resolves.
  links:
    not_found: info
theme:
  name: mkdocs
nav:
  - Home: index.md
  - Guides:
      - Architecture: architecture.md
      - Compose a hypernetwork: compose.md
      - Reuse the blocks: reuse_blocks.md
      - Configuration: configuration.md
      - Train in code: train_in_code.md
      - Baselines: baselines.md
      - Command line: cli.md
      - LIBERO: libero.md
      - LeRobot: lerobot.md
      - Guarantees: guarantees.md
      - Benchmarks: benchmarks.md
  - API reference:
      - Overview: api/index.md
      - Configs: api/configuration.md
      - DISCPolicy: api/policy.md
      - Hypernetwork blocks: api/hyper.md
      - Target: api/target.md
      - Encoders and augmentation: api/encoders.md
      - Temporal ensembling: api/ensemble.md
      - Baselines: api/baselines.md
      - Policy files and releases: api/files.md
  - Results:
      - Meta-World: metaworld.md
      - Shared scene: shared_scene.md
      - Wording: wording.md
      - All results: results.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              # types live in the signatures; a documented parameter the signature lacks
              # is still an error
              warn_missing_types: false
              warn_unknown_params: true
            show_source: false
            show_root_heading: true
            show_signature_annotations: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
