# Real flights that a developer machine or CI has beside the checkout, under
# ../shared/data (or $OFBENCH_DATA): never shipped, never copied into the repository.
# Each is imported with the suite's own importer and calibrated by `bench calibrate`
# from its own images on first use (bench/recordings.py, docs/real_flights.md), and
# cached outside any checkout. Absent recordings are skipped with one line.
name: real
description: real recordings under ../shared/data (not shipped), imported + calibrated on first use
recordings:
  - name: ris_flight
    source: ris_flight          # folder under the data root
    # `bench import` arguments; {source} is the recording's folder, {here} bench/importers
    import: [folder, "{source}/frames", --mocap, "{source}/mocap_data.mat",
             --mapping, "{here}/ris_flight.mapping.yaml",
             --mocap-offset-s, "-0.084",          # the authors' 42 mocap samples
             --derive, "gyro,accel,range", from, mocap]
    calibrate: [--write, --crop]                  # `bench calibrate LOG` arguments
