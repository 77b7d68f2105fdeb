"""kinesync: 3D gait kinematics from unsynchronised ordinary cameras.

Modules
-------
simulate   synthetic studies with known truth (cameras, gait, rods, rendered AVI)
video      streaming frame reader
digitise   sub-pixel blob detection, tracking and labelling
dlt        11-parameter Direct Linear Transformation: calibrate, project, triangulate
filtering  DFT low-pass with Fourier upsampling, Butterworth, smoothing spline, gaps
sync       sub-frame clock offset between cameras (peak, xcorr, geometric)
reconstruct synchronised 3D reconstruction of whole trials
study      reading and validating study folders
io         Parquet / JSON writing with fixed settings, atomic renames and provenance
"""

__version__ = "0.1.0"
