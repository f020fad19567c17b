"""The simulation's ``jaxcloth`` commands: ``flatten``, ``sweep``, ``tune``, ``starts build``,
``check`` and ``demo``.

Each module holds :class:`~jaxcloth.cli.options.Command` objects that pyproject.toml registers in
the ``jaxcloth.commands`` entry-point group; :mod:`jaxcloth.cli` finds them there, so the
``jaxcloth`` package does not import ``envs``. :mod:`envs.commands.episode_options` is the table of the
episode options that these commands and the experiment scripts share.
"""
