"""``python -m elbow_jax.cli.sweep``: host devices are set before JAX starts its CPU backend, then :func:`cli.main`."""

import sys

import elbow_jax.cli.sweep.hostdev as hostdev

hostdev.configure_host_devices(hostdev.devices_from_argv(sys.argv[1:]))

import elbow_jax.cli.sweep.cli as cli  # noqa: E402

cli.enable_compilation_cache()
sys.exit(cli.main())
