# The population study of issue 13: GPC+I against PID over every shipped gait and three
# patients, at the paper's 100 Hz. 84 subject-sides x 3 patients = 252 cases, each a GPC+I
# and a PID run of 10 strides; one identification per patient (3).
#   .venv/bin/study config/study_population.yaml --workers 2     (ros2 run gpcleg_ros study ...)
# Axes (gpcleg_ros/study.py): gait, patients, stride_time_s, configs, controllers.
description: >-
  Every shipped subject-side of Fukuchi et al. 2018 (overground, comfortable speed) with the
  nominal, light and heavy patients at the paper's 100 Hz design.
gait: all                          # the 84 subject-sides (WBDS01..WBDS42, R and L)
patients: [nominal, light, heavy]  # presets: study.PATIENT_PRESETS (light x0.8, heavy x1.3 masses and inertias)
stride_time_s: [1.09]              # Bovi et al. 2011
configs: [paper_100hz]
controllers: [gpc, pid]
strides: 10
bags: false                        # bags of 504 runs are ~1 GB: keep them with --keep-bags
