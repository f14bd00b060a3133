site_name: elbow-jax
site_description: Learning torque control of an elbow joint in JAX
repo_name: elbow-jax
docs_dir: docs
strict: true
theme:
  name: material
  features: [navigation.sections, navigation.indexes, content.code.copy, search.highlight]
nav:
  - Home: index.md
  - Getting started: guide/getting_started.md
  - Guides:
      - The paper reproduction: guide/paper.md
      - The model, the MDP and the metrics: guide/model.md
      - Train, sweep, compare: guide/train.md
      - Sweeps and Ray: guide/sweeps.md
      - Rehabilitation: guide/rehabilitation.md
      - The exoskeleton: guide/exoskeleton.md
      - The patient's muscles: guide/muscles.md
      - The two-joint arm: guide/arm.md
      - Deploy: guide/deploy.md
      - Notebooks: guide/notebooks.md
  - Learners:
      - learners/index.md
      - Value-based (DQN, PQN): learners/value.md
      - PPO: learners/ppo.md
      - Actor-critic (SAC, TD3, DDPG): learners/actor_critic.md
      - APG: learners/apg.md
      - Continuous torque: learners/continuous.md
      - Time to quality: learners/time_to_quality.md
      - Best and final parameters: learners/best_selection.md
  - Results:
      - Benchmarks: results/benchmarks.md
      - Rehabilitation table: results/rehab_table.md
      - SAC comparison: comparison_sac.md
  - API reference:
      - elbow_jax.dynamics: api/dynamics.md
      - elbow_jax.muscles: api/muscles.md
      - elbow_jax.env: api/env.md
      - elbow_jax.arm: api/arm.md
      - elbow_jax.agents: api/agents.md
      - elbow_jax.controllers: api/controllers.md
      - elbow_jax.evaluation: api/evaluation.md
      - elbow_jax.deploy: api/deploy.md
      - elbow_jax.cli: api/cli.md
      - elbow_jax.io: api/io.md
exclude_docs: |
  rehab.md
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  # The learner pages render their learner's main objects again beside the API reference: a cross-reference
  # resolves to the rendering closest to the page that makes it, instead of failing as ambiguous.
  - autorefs:
      resolve_closest: true
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
