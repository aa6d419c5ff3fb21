"""The feature stage: denser SIFT and bundle adjustment (``sift_ba``), keypoint adjustment
(``keypoints``), featuremetric bundle adjustment (``featuremetric``), and the held-out checks that
decide every stage (``evidence``). Builds on :mod:`colporf.colmap`; ``colporf.refine`` runs it."""
