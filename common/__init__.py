"""What every platoon process shares: SO(3) helpers, airframe parameters and aerodynamics,
scenario configuration and (later) the wire messages. See docs/SYMBOLS.md for the symbol table."""
