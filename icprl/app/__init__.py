"""The command line around the runtime: flags and plan (:mod:`.cli`), the live console, search
spaces, benchmarks."""
