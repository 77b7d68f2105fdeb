"""Rule digitise: sub-pixel 2D marker tracks of one trial x camera (control points for the calibration).

Manual tracks (``digitised/<trial>/<camera>.csv``, input ``digitised``) replace automatic digitisation.
"""

import logging
import time

import pandas as pd

from kinesync.digitise import digitise_calibration, digitise_markers
from kinesync.io import provenance, write_parquet
from kinesync.manual import read_digitised
from kinesync.video import container_times_s, frame_times_s, open_video
from kinesync.workflow import run_script

log = logging.getLogger("kinesync.digitise")


class Progress:
    """Logs frames done / total and the decoding rate."""

    def __init__(self):
        self.start, self.total = time.perf_counter(), None

    def __call__(self, done, total):
        self.total = total
        rate = done / max(time.perf_counter() - self.start, 1e-9)
        log.info("frames %d / %s (%.0f frames/s)", done, total if total and total > 0 else "?", rate)


def manual(snakemake):
    study, path = snakemake.params.study, snakemake.input.digitised
    m = study["manual"]
    has_video = "video" in snakemake.input.keys()
    height = open_video(snakemake.input.video).height_px if has_video else m["height_px"]
    log.info("manual tracks %s (camera %d, DLTdv origin %s)", path, m["camera_index"], m["origin"])
    table = read_digitised(
        path,
        markers=study["markers"],
        fps=study["fps"],
        camera_index=m["camera_index"],
        origin=m["origin"],
        height_px=height,
    )
    meta = provenance(inputs={"digitised": path}, kind=study["kind"], source="manual", manual=m)
    write_parquet(table, snakemake.output[0], metadata=meta)


def main(snakemake):
    if "digitised" in snakemake.input.keys():
        manual(snakemake)
        return
    s, study = snakemake.params.settings, snakemake.params.study
    video = snakemake.input.video
    detect = {
        "threshold_sigma": s["threshold_sigma"],
        "min_area_px": s["min_area_px"],
        "max_area_px": s["max_area_px"],
        "subpixel": s["subpixel"],
    }
    progress = Progress()
    extra = {}
    common = {"progress": progress, "progress_every": s["progress_every_frames"], **detect}
    if study["kind"] == "calibration":
        clicks = pd.read_csv(snakemake.input.clicks)
        clicks = clicks[clicks["camera"] == study["camera"]][["point", "u", "v"]].reset_index(drop=True)
        table = digitise_calibration(
            video, clicks, max_click_distance_px=s["max_click_distance_px"], **common
        )
    else:
        # container timestamps: uniform -> time_s = frame / fps; variable frame rate -> the container times
        # (first frame at 0), which the filter resamples onto the uniform fps grid
        times = container_times_s(frame_times_s(video), fps=study["fps"], source=video)
        if times is not None:
            log.warning("variable frame rate: time_s from the container timestamps (%d frames)", times.size)
        extra["uniform_times"] = times is None
        if study.get("interlaced"):
            log.info(
                "interlaced (%s): fields digitised as images at %g Hz", study["interlaced"], 2 * study["fps"]
            )
            extra["interlaced"] = study["interlaced"]
        table = digitise_markers(
            video,
            markers=study["markers"],
            kind=study["kind"],
            fps=study["fps"],
            min_found_fraction=s["min_found_fraction"],
            # with three or more cameras a marker this camera rarely finds is kept (the others reconstruct it)
            rarely_found="warn" if study["n_cameras"] >= 3 else "raise",
            deblend=s["deblend"],
            frame_times_s=times,
            fields=study.get("interlaced"),
            **common,
        )
    meta = provenance(config=s, inputs={"video": video}, n_frames=progress.total, kind=study["kind"], **extra)
    write_parquet(table, snakemake.output[0], metadata=meta)


if "snakemake" in globals():
    run_script(snakemake, main)  # noqa: F821
