"""`python -m planner_service.kernels`: build the hand-written kernels ahead (whatever this CPU is: the library is
checked where it is loaded), and print where the library is."""

from planner_service.kernels.build import build, compiler, library_path

cc = compiler()
if cc is None:
    raise SystemExit("no C compiler (cc, gcc or $CC)")
path = library_path()
build(cc, path)
print(path)
