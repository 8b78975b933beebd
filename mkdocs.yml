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
      - Architecture:
          - Overview: architecture.md
          - Four parameter rows per token: architecture/cpu_g4.md
          - Does the refinement do anything?: architecture/refinement.md
      - Compose a hypernetwork: compose.md
      - Reuse the blocks: reuse_blocks.md
      - Configuration: configuration.md
      - Train in code: train_in_code.md
      - Baselines: baselines.md
      - Command line: cli.md
      - LIBERO: libero.md
      - LeRobot: lerobot.md
      - Guarantees: guarantees.md
      - Benchmarks:
          - Overview: benchmarks.md
          - Numbers on this machine: benchmarks/cpu.md
      - Studies (experiments as data): studies.md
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
      - Meta-World:
          - Overview: metaworld.md
          - Results on this machine: metaworld/results.md
          - Paraphrased instructions: metaworld/paraphrases.md
          - "Paraphrases: three seeds, Octo-style, Diffusion Policy": metaworld/paraphrases_baselines.md
          - Parameter manifold and same-scene pairs: metaworld/manifold.md
          - Plots and few-shot against FiLM + LoRA: metaworld/fewshot.md
          - Few-shot against the other policies: metaworld/fewshot_baselines.md
          - Why some tasks failed: metaworld/failures.md
      - Shared scene:
          - Overview: shared_scene.md
          - Results on this machine: shared_scene/results.md
          - The cpu preset at the current code: shared_scene/cpu_preset.md
          - WIN-only DISC and Diffusion Policy: shared_scene/win_only.md
      - Wording: wording.md
      - All results:
          - Overview: results.md
          - "ML45: recipe, baselines, refinement": measurements/ml45.md
          - "ML45: paraphrases, manifold, language swap": measurements/paraphrases.md
          - "ML45: few-shot adaptation": measurements/fewshot.md
          - Shared scene: measurements/shared_scene.md
          - Speed and memory: measurements/cost.md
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
