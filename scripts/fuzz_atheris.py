"""Coverage-guided fuzzing of one scripts.fuzz_inputs target with atheris (libFuzzer).

    python -m scripts.fuzz_atheris TARGET SECONDS      (or fuzz_inputs --atheris SECONDS --target TARGET)

fidex's own modules and the standard parsers they lean on are imported instrumented, so libFuzzer
keeps the inputs that reach new code in tests/fuzz_corpus/TARGET/. Needs `pip install atheris`.
"""

import sys

try:
    import atheris
except ImportError:
    sys.exit("fuzz_atheris: atheris is not installed (pip install 'fidex[fuzz]')")

with atheris.instrument_imports(include=["fidex_graph", "fidex", "json", "tomllib", "yourdfpy"]):
    from scripts import fuzz_inputs

if __name__ == "__main__":
    if len(sys.argv) != 3 or sys.argv[1] not in fuzz_inputs.targets() or not sys.argv[2].isdigit():
        sys.exit(f"usage: python -m scripts.fuzz_atheris TARGET SECONDS (targets: "
                 f"{', '.join(fuzz_inputs.targets())})")
    target = fuzz_inputs.targets()[sys.argv[1]]
    target.check(fuzz_inputs.seeds(target.name)[0], fuzz_inputs.Path(fuzz_inputs.tempfile.mkdtemp()))  # lazy imports
    fuzz_inputs.run_atheris(target, int(sys.argv[2]))
