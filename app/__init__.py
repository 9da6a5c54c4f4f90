"""The thin outer layer: console script, figures and (later) the HTTP service."""
