"""Paper-figure and sweep studies: each module has ``validate``, ``compute`` and ``plot``.

``validate(settings: dict) -> settings`` raises ConfigError naming ``figure.<key>``;
``compute(settings, *, seed) -> (columns, summary)`` returns numbers only (equal-length
numpy columns and a JSON-able summary); ``plot(columns, summary, path)`` draws the PNG.
"""
