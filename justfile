# Common jobs. `just` comes with the dev extras (PyPI: rust-just); every recipe is also a plain command.
py := ".venv/bin/python"

# create .venv and install reloc (torch pinned to the CPU build by constraints.txt)
setup:
    bash scripts/setup.sh

# the whole test suite (what CI runs)
test *ARGS:
    bash scripts/test.sh {{ARGS}}

lint:
    {{py}} -m ruff check reloc tests pipelines

# the no-argument demo: synthetic scene -> model -> recordings/demo.rrd
demo:
    {{py}} -m reloc.run

# train + evaluate on ../shared/data/rooftop and print the README table
bench-rooftop:
    {{py}} pipelines/rooftop.py

# speed and accuracy of the same streams: rooftop test frames, the walk, the demo; 480x270 and 1080p; offline and live
bench-run:
    {{py}} pipelines/bench_run.py

# real captures of other places (docs/devset.md; NAMES=lab_room is the held-out one): train, stream the test split
bench-devset NAMES="desk_bottle,beer,fox" *ARGS:
    {{py}} pipelines/devset.py --names {{NAMES}} {{ARGS}}

# the rooftop test stretches through reloc.run with the map: PoseNet raw / filtered, refined, fused
bench-filter:
    {{py}} pipelines/rooftop_filter.py

# the refiner's choices re-checked on rooftop's validation split (docs/experiments.md)
bench-choices:
    {{py}} pipelines/rooftop_choices.py

# label the rooftop frames with pycolmap and compare to the reference poses
# (just bench-label video, just bench-label folder --known-intrinsics)
bench-label MODE="folder" *ARGS:
    {{py}} pipelines/rooftop_label.py {{MODE}} {{ARGS}}

# label the development captures (docs/devset.md) and compare with their references (NAMES=lab_room: held out)
bench-label-devset NAMES="beer_video,fox,desk_bottle,beer" *ARGS:
    {{py}} pipelines/label_devset.py --names {{NAMES}} {{ARGS}}

# labelling a four-fold symmetric object on a repeated floor: an orbit video or a ring of stills (--small)
bench-label-synthetic MODE="orbit" *ARGS:
    {{py}} pipelines/label_synthetic.py {{MODE}} {{ARGS}}

# robustness table: corruptions x severities, PoseNet, the SIFT peer and PoseNet + map
bench-robust:
    {{py}} pipelines/rooftop_robust.py

# the PoseNet paper's nine analyses -> docs/paper.md (about 45 min on 2 cores; --quick: a minute)
paper *ARGS:
    {{py}} pipelines/paper.py {{ARGS}}

# long run: a synthetic 1080p video of MINUTES minutes, memory and fps per minute, the .rrd verified
soak MINUTES="10":
    {{py}} pipelines/soak_run.py --minutes {{MINUTES}}
