"""Rule filter: gap handling, low-pass filter and Fourier upsampling of one camera's 2D tracks."""

import logging

from kinesync.filtering import filter_tracks, gap_frames, resolve_cutoff_hz
from kinesync.io import provenance, read_parquet, write_parquet
from kinesync.workflow import run_script

log = logging.getLogger("kinesync.filter")


def main(snakemake):
    settings, trial = snakemake.params.settings, snakemake.params.trial
    source = str(snakemake.input.tracks)
    tracks = read_parquet(snakemake.input.tracks)
    mode = settings["cutoff_mode"] if trial["kind"] == "gait" else "hz"
    cutoff_hz = resolve_cutoff_hz(
        read_parquet(snakemake.input.reference) if mode == "harmonic" else None,
        fps=trial["reference_fps"],
        mode=mode,
        value=settings["cutoff_hz"],
        harmonic=settings["cutoff_harmonic"],
        source=str(snakemake.input.reference),
    )
    log.info("cut-off %.3f Hz (%s), method %s", cutoff_hz, mode, settings["method"])
    max_gap = settings["max_gap_frames"]
    if max_gap is None:
        max_gap = gap_frames(settings["max_gap_s"], trial["fps"])
    log.info("gaps of up to %d frames are filled", max_gap)
    adaptive = settings["adaptive"] and trial["kind"] == "gait"  # rods: the paper's fixed cut-off
    filtered = filter_tracks(
        tracks,
        fps=trial["fps"],
        method=settings["method"],
        cutoff_hz=cutoff_hz,
        upsample=settings["upsample"],
        max_gap_frames=max_gap,
        min_segment_frames=settings["min_segment_frames"],
        order=settings["butterworth_order"],
        markers=trial["markers"],
        # with three or more cameras a marker this camera barely sees is left out (the others reconstruct it)
        missing_ok=trial["n_cameras"] >= 3,
        adaptive=adaptive,
        pair_midpoints=settings["pair_midpoints"],
        source=source,
    )
    cutoffs = filtered.attrs.get("cutoffs_hz", {})
    noise_px = filtered.attrs.get("noise_px")
    if adaptive:
        log.info("video noise level %s px (bounds each marker's noise estimate)", noise_px)
        log.info(
            "adaptive cut-offs (Hz, per segment): %s",
            ", ".join(
                f"{m} {'/'.join('-' if c is None else f'{c:.2f}' for c in cs)}" for m, cs in cutoffs.items()
            ),
        )
    notes = list(filtered.attrs.get("warnings", []))
    resampled = bool(filtered.attrs.get("resampled", False))  # variable-frame-rate times: onto the fps grid
    if resampled:
        log.warning(
            "non-uniform time_s (variable frame rate): resampled onto the uniform %g fps grid", trial["fps"]
        )
    for note in notes:
        log.warning("%s", note)
    filtered.attrs = {}
    meta = provenance(
        config=settings,
        inputs={"tracks": snakemake.input.tracks},
        cutoff_hz=cutoff_hz,
        cutoffs_hz=cutoffs,
        noise_px=noise_px,
        warnings=notes,
        resampled=resampled,
    )
    write_parquet(filtered, snakemake.output[0], metadata=meta)


if "snakemake" in globals():
    run_script(snakemake, main)  # noqa: F821
