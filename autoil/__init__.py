"""autoil: the CLI (:mod:`autoil.cli`), the shared interfaces (:mod:`autoil.core`) and, later,
the recipe conductor. Importing this package does no work."""
