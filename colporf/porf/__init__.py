"""The joint stage (PoRF): the normalised scene (``scene``), the fields (``fields``), volume
rendering (``render``), the loss terms (``losses``, ``model``), the optimisation loop
(``trainer``), and ``colporf mesh`` (``mesh``). Builds on :mod:`colporf.colmap`."""
