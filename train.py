"""Train one DQN on the elbow MDP (the paper's setup by default); see ``python train.py --help``."""

import sys

from elbow_jax.cli.train import main

if __name__ == "__main__":
    sys.exit(main())
