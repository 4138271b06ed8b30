"""The four commands (``fastsweep demo | train | eval | predict``), each a thin module of argument
parsing and printing over the floors below; :mod:`.args` is what they share. No command imports
another."""
