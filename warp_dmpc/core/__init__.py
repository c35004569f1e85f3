"""What every layer shares: named errors, the config machinery (typed dataclasses, tagged unions,
TOML) and atomic writes. Imports nothing else of the package."""
