# Alerting rules for boneset (checked by `promtool check rules` and unit-tested by
# `promtool test rules rules-test.yml` in tests/metrics_promtool.rs).
#
# boneset_queue_depth and boneset_jobs count the shared store, so every replica reports the
# same value: take max(), never sum(). boneset_job_duration_seconds counts the jobs each
# replica finished: sum() over replicas.
groups:
  - name: boneset
    rules:
      - alert: BonesetJobsFailing
        # More than a quarter of the jobs finished in the last 15 minutes failed, and at least
        # three did (one bad upload is not an incident).
        expr: |
          (
            sum(increase(boneset_job_duration_seconds_count{outcome="failed"}[15m]))
              / sum(increase(boneset_job_duration_seconds_count[15m]))
          ) > 0.25
          and sum(increase(boneset_job_duration_seconds_count{outcome="failed"}[15m])) >= 3
        for: 5m
        labels:
          severity: page
        annotations:
          summary: "boneset: {{ $value | humanizePercentage }} of recent jobs failed"
          description: >-
            More than 25 % of the jobs finished in the last 15 minutes failed. Read the failed
            jobs' `error` (GET /v1/jobs?status=failed) and the replicas' logs (`job finished`
            with status failed); an engine-failure type points at the service, invalid-case
            types at the uploads.

      - alert: BonesetQueueGrowing
        # Jobs wait and the queue has grown over the last 30 minutes: the replicas do not keep
        # up (too few, stuck, or none claiming).
        expr: |
          max(boneset_queue_depth) > 10
          and max(boneset_queue_depth) - max(boneset_queue_depth offset 30m) > 0
        for: 15m
        labels:
          severity: ticket
        annotations:
          summary: "boneset: {{ $value }} jobs queued and the queue keeps growing"
          description: >-
            More than 10 jobs have waited and the queue is longer than 30 minutes ago. Check
            that the replicas are ready (/readyz), that they claim jobs (boneset_jobs_running_here),
            and scale out (deploy/kubernetes/postgres/60-hpa.yaml).
