"""Paper-figure and sweep studies: each module has ``validate``, ``compute`` and ``plot``.

``validate(settings: dict) -> settings`` raises ConfigError naming ``figure.<key>``;
``compute(settings, *, seed) -> (columns, summary)`` returns numbers only (equal-length
numpy columns and a JSON-able summary); ``plot(columns, summary, path)`` draws the PNG;
``quick(settings) -> settings`` (optional) shrinks the run for ``--quick``.

A module takes part once it is registered in pyproject.toml's
``[project.entry-points."softarm.figures"]`` table (``synthesis.figures`` discovers the
group, so synthesis does not import this package). Shared settings helpers live in
``studies.common``.
"""
