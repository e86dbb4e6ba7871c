"""What the three processes agree on, and nothing else: the episode format on disk and as
an archive (schema, metadata, atomic files, validation, the crash-safe recorder), interval
statistics, LeRobot conversion and the client of the server's REST API.

`server`, `control` and `learning` depend on this package and never on each other (except
`learning` on `control`, to run rollouts); it depends on none of them
(tests/test_layering.py walks the imports).
"""
