# Unit tests of boneset-rules.yml: `promtool test rules rules-test.yml`.
rule_files:
  - boneset-rules.yml

evaluation_interval: 1m

tests:
  # Two replicas; after 10 minutes one starts failing every job it finishes.
  - interval: 1m
    input_series:
      - series: 'boneset_job_duration_seconds_count{instance="a",outcome="succeeded"}'
        values: '0+2x40'
      - series: 'boneset_job_duration_seconds_count{instance="b",outcome="succeeded"}'
        values: '0+2x10 20x30'
      - series: 'boneset_job_duration_seconds_count{instance="b",outcome="failed"}'
        values: '0x10 0+2x30'
    alert_rule_test:
      - eval_time: 8m
        alertname: BonesetJobsFailing
        exp_alerts: []
      - eval_time: 30m
        alertname: BonesetJobsFailing
        exp_alerts:
          - exp_labels:
              severity: page
            exp_annotations:
              summary: "boneset: 50% of recent jobs failed"
              description: "More than 25 % of the jobs finished in the last 15 minutes failed. Read the failed jobs' `error` (GET /v1/jobs?status=failed) and the replicas' logs (`job finished` with status failed); an engine-failure type points at the service, invalid-case types at the uploads."

  # A few failures among many successes do not page.
  - interval: 1m
    input_series:
      - series: 'boneset_job_duration_seconds_count{instance="a",outcome="succeeded"}'
        values: '0+10x40'
      - series: 'boneset_job_duration_seconds_count{instance="a",outcome="failed"}'
        values: '0+1x40'
    alert_rule_test:
      - eval_time: 30m
        alertname: BonesetJobsFailing
        exp_alerts: []

  # The same queue depth on two replicas (the store's), growing from 2 to 62 over an hour.
  - interval: 1m
    input_series:
      - series: 'boneset_queue_depth{instance="a"}'
        values: '2+1x60'
      - series: 'boneset_queue_depth{instance="b"}'
        values: '2+1x60'
    alert_rule_test:
      - eval_time: 20m
        alertname: BonesetQueueGrowing
        exp_alerts: []
      - eval_time: 60m
        alertname: BonesetQueueGrowing
        exp_alerts:
          - exp_labels:
              severity: ticket
            exp_annotations:
              summary: "boneset: 62 jobs queued and the queue keeps growing"
              description: "More than 10 jobs have waited and the queue is longer than 30 minutes ago. Check that the replicas are ready (/readyz), that they claim jobs (boneset_jobs_running_here), and scale out (deploy/kubernetes/postgres/60-hpa.yaml)."

  # A long queue that is draining does not alert.
  - interval: 1m
    input_series:
      - series: 'boneset_queue_depth{instance="a"}'
        values: '80-1x60'
    alert_rule_test:
      - eval_time: 60m
        alertname: BonesetQueueGrowing
        exp_alerts: []
