"""Device profiles shipped with memvln-edge (TOML files beside this one; see docs/profiles.md)."""
