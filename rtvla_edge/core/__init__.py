"""The floor every other package stands on: numpy, opencv and the standard library only.

    errors    the one error hierarchy (every failure a user sees is one of these)
    config    architecture as frozen dataclasses, to and from plain dicts
    profiles  model profiles (TOML): architecture, parity tolerances, gate limits and their schema
    tokens    token-id helpers shared by the torch models and the runtime
    scenes    seeded synthetic driving scenes, or a folder of frames
    paths     the cache root, and files named by their sha256
    untrusted the one reader for files handed in: bounded bytes, bounded JSON/TOML, contained paths
    schema    declared schemas for what those files hold: types, ranges, keys, no coercion
    image_header  a JPEG's or PNG's pixel size, read before anything decodes it
"""
