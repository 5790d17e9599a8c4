"""`dvf watch --web`: a live view of a run in the browser (model, replay of a finished run's files, the server).

Only dvf.web.server imports the server library (aiohttp, the `web` extra), and only `dvf watch --web` imports it.
"""
