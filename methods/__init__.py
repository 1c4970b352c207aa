"""Built-in method plug-ins, one folder each. Registered through entry points in
``pyproject.toml``; the core never imports this package."""
