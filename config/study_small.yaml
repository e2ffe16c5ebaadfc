# A small population study for a quick look (and the README's first study command):
# 2 gaits x 2 patients = 4 cases, 2 identifications, 5 strides per run.
#   .venv/bin/study config/study_small.yaml --output /tmp/study_small
description: >-
  The mean gait and the subject with the worst GPC+I knee of issue 13's hand-made cases,
  for the nominal and the heavy patient.
gait: [mean, WBDS17 R]
patients: [nominal, heavy]
stride_time_s: [1.09]
configs: [paper_100hz]
controllers: [gpc, pid]
strides: 5
