"""The jobs behind the command lines: ``train`` and its flags, ``sweep``, ``compare``, ``suite`` and ``export``,
reached as ``elbow-jax COMMAND`` (:mod:`elbow_jax.cli.main`) or through the ``train.py``/``sweep.py`` fronts."""
