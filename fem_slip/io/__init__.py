"""Input and output of results: ``result.Result`` (fields, observables,
solver report; JSON/NPZ/XDMF), ``files`` (field files, XDMF writers),
``compare`` (cross-validation of two solutions), ``stamp`` (the header of a
generated result file)."""
