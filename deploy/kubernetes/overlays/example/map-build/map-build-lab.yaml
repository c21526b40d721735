# The lab map: the lab rig (rig.json: a stiffer bumper, a heavier piston) over the lab's
# test envelope, finer than the reference grid: 0-400 kPa in 5 kPa steps (81), 5-60 kg (45),
# drop heights 0.05-0.6 m (45) = 164,025 scenarios: about a minute of CPU in all at the
# README's 0.2-0.4 ms of CPU per scenario, some 10 s per shard at 7 shards (a map about six
# times the reference map's 27,797 scenarios and 3 MB).
apiVersion: batch/v1
kind: Job
metadata:
  name: impactometer-map-build
spec:
  completions: 7
  parallelism: 7
  template:
    spec:
      containers:
        - name: map-build
          args:
            - map
            - build
            - --id
            - lab
            - --rig
            - /config/rig.json
            - --pressure-pa
            - 0,400000,81
            - --mass-kg
            - 5,60,45
            - --drop-height-m
            - 0.05,0.6,45
            - -o
            - /maps/parts/lab/shard-$(JOB_COMPLETION_INDEX).part.json
          env:
            - name: IMPACTOMETER_SHARD_COUNT
              value: "7"
