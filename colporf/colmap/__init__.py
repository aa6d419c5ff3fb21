"""COLMAP in and out: reading a project and its images (``colmap_io``), the private workspace every
COLMAP call runs in (``workspace``), camera models and physical cameras (``cameras``), rigs
(``rigs``), and writing the refined model (``writer``). The bottom of the stages: imports only the
package root and ``colporf.geometry`` (``writer`` names ``porf.scene.Normalisation`` in an annotation,
never at run time)."""
