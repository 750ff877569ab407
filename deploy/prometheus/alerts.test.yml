# Unit tests of deploy/prometheus/alerts.yml:  promtool test rules deploy/prometheus/alerts.test.yml
# Every rule has a case where it fires (after its `for:`) and cases where it must not (before its
# `for:` has passed, a short episode, a healthy service). Series notation: "a+bxN" is N+1 samples
# a, a+b, ..., one every `interval`; "_xN" is N missing ones. The alerts' annotations are compared
# in full (templates included).
rule_files:
  - alerts.yml

evaluation_interval: 10s

tests:
  # ------------------------------------------------------------------ OilpipeStationLocalMode
  # NPS1 goes to local mode at 60 s (its watchdog tripped) and stays; NPS2 keeps running.
  - interval: 10s
    input_series:
      - series: 'oilpipe_station_state{job="oilpipe-controller", instance="controller:9108", station="NPS1", state="local_mode"}'
        values: '0x5 1x20'
      - series: 'oilpipe_station_state{job="oilpipe-controller", instance="controller:9108", station="NPS1", state="running"}'
        values: '1x5 0x20'
      - series: 'oilpipe_station_state{job="oilpipe-controller", instance="controller:9108", station="NPS2", state="local_mode"}'
        values: '0x25'
      - series: 'oilpipe_station_state{job="oilpipe-controller", instance="controller:9108", station="NPS2", state="running"}'
        values: '1x25'
    alert_rule_test:
      - eval_time: 50s   # both remote
        alertname: OilpipeStationLocalMode
        exp_alerts: []
      - eval_time: 80s   # NPS1 local for 20 s: pending, not yet 30 s
        alertname: OilpipeStationLocalMode
        exp_alerts: []
      - eval_time: 120s  # NPS1 local for 60 s: firing, for NPS1 only
        alertname: OilpipeStationLocalMode
        exp_alerts:
          - exp_labels:
              severity: critical
              job: oilpipe-controller
              instance: controller:9108
              station: NPS1
            exp_annotations:
              summary: "NPS1 in local mode on controller:9108"
              description: "The station PLC of NPS1 reports local mode for more than 30 s: its heartbeat watchdog tripped (the controller's heartbeat stopped for longer than max(3 cycles, watchdog_min_s)) or the station was released to local on site. The controller does not command this station until it takes it back. Check the controller's liveness (/healthz), the plant link and the station's event log."

  # A watchdog trip the controller takes back within 20 s: no alert.
  - interval: 10s
    input_series:
      - series: 'oilpipe_station_state{job="oilpipe-controller", instance="controller:9108", station="NPS2", state="local_mode"}'
        values: '0x5 1 1 0x20'
    alert_rule_test:
      - eval_time: 70s
        alertname: OilpipeStationLocalMode
        exp_alerts: []
      - eval_time: 150s
        alertname: OilpipeStationLocalMode
        exp_alerts: []

  # ------------------------------------------------------------------ OilpipeFallbackActive
  # Fallback (PID) from 40 s on, for good.
  - interval: 10s
    input_series:
      - series: 'oilpipe_controller_fallback_active{job="oilpipe-controller", instance="controller:9108", kind="none"}'
        values: '0x3 _x30'
      - series: 'oilpipe_controller_fallback_active{job="oilpipe-controller", instance="controller:9108", kind="pid"}'
        values: '_x4 1x30'
    alert_rule_test:
      - eval_time: 30s   # Auto
        alertname: OilpipeFallbackActive
        exp_alerts: []
      - eval_time: 150s  # Fallback for 110 s: pending, not yet 2 min
        alertname: OilpipeFallbackActive
        exp_alerts: []
      - eval_time: 200s  # Fallback for 160 s: firing
        alertname: OilpipeFallbackActive
        exp_alerts:
          - exp_labels:
              severity: warning
              job: oilpipe-controller
              instance: controller:9108
              kind: pid
            exp_annotations:
              summary: "Controller in Fallback (pid) on controller:9108"
              description: "The controller has been in the Fallback mode (kind pid: pid = the PID baseline controls, hold = the commands are held) for more than 2 minutes, longer than the 30 healthy cycles after a plant-link loss. The adaptive MPC is not in command; see the fallback reason in the historian's mode_change events or the dispatch server's FallbackActive alarm."

  # The 30 cycles (60 s) of Fallback after a plant-link loss, then Auto again: no alert.
  - interval: 10s
    input_series:
      - series: 'oilpipe_controller_fallback_active{job="oilpipe-controller", instance="controller:9108", kind="hold"}'
        values: '0x2 1x5 0x30'
    alert_rule_test:
      - eval_time: 80s
        alertname: OilpipeFallbackActive
        exp_alerts: []
      - eval_time: 300s
        alertname: OilpipeFallbackActive
        exp_alerts: []

  # ------------------------------------------------------------------ OilpipeCycleOverruns
  # An overloaded host: one overrun every 10 s from the start.
  - interval: 10s
    input_series:
      - series: 'oilpipe_controller_overruns_total{job="oilpipe-controller", instance="controller:9108"}'
        values: '0+1x40'
    alert_rule_test:
      - eval_time: 90s   # over the threshold since 30 s: pending
        alertname: OilpipeCycleOverruns
        exp_alerts: []
      - eval_time: 200s  # firing; 20 overruns in the window (the series starts at 0 s)
        alertname: OilpipeCycleOverruns
        exp_alerts:
          - exp_labels:
              severity: warning
              job: oilpipe-controller
              instance: controller:9108
            exp_annotations:
              summary: "Control cycles overrunning on controller:9108"
              description: "20 control cycles in the last 5 minutes started more than 10 % of the period after their deadline. The host is overloaded or a stage is slow (oilpipe_controller_stage_duration_seconds, oilpipe_controller_stage_over_budget_total); a long stall lets the stations' watchdog take them to local mode."

  # A healthy service (no overrun) and one with a single hiccup: no alert.
  - interval: 10s
    input_series:
      - series: 'oilpipe_controller_overruns_total{job="oilpipe-controller", instance="a:9108"}'
        values: '0x40'
      - series: 'oilpipe_controller_overruns_total{job="oilpipe-controller", instance="b:9108"}'
        values: '0x10 1x30'
    alert_rule_test:
      - eval_time: 200s
        alertname: OilpipeCycleOverruns
        exp_alerts: []
      - eval_time: 400s
        alertname: OilpipeCycleOverruns
        exp_alerts: []

  # ------------------------------------------------------------------ OilpipePlantLinkDown
  # The plant stops answering at 60 s.
  - interval: 10s
    input_series:
      - series: 'oilpipe_controller_link_up{job="oilpipe-controller", instance="controller:9108"}'
        values: '1x5 0x20'
    alert_rule_test:
      - eval_time: 50s
        alertname: OilpipePlantLinkDown
        exp_alerts: []
      - eval_time: 80s   # down for 20 s: pending
        alertname: OilpipePlantLinkDown
        exp_alerts: []
      - eval_time: 100s  # down for 40 s: firing
        alertname: OilpipePlantLinkDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: oilpipe-controller
              instance: controller:9108
            exp_annotations:
              summary: "Plant link down on controller:9108"
              description: "The controller has had no answer from the plant for more than 30 s. It writes nothing and the stations' own watchdog holds them in local mode; on return it goes through Fallback for 30 cycles. Failed requests by category: oilpipe_controller_link_failures_total."

  # A 20 s drop that heals: no alert.
  - interval: 10s
    input_series:
      - series: 'oilpipe_controller_link_up{job="oilpipe-controller", instance="controller:9108"}'
        values: '1x5 0 0 1x20'
    alert_rule_test:
      - eval_time: 80s
        alertname: OilpipePlantLinkDown
        exp_alerts: []
      - eval_time: 200s
        alertname: OilpipePlantLinkDown
        exp_alerts: []

  # ------------------------------------------------------------------ OilpipeHistorianStalled
  # The historian cannot write from 60 s on (disk full: backlog, historian_ok 0).
  - interval: 10s
    input_series:
      - series: 'oilpipe_controller_historian_ok{job="oilpipe-controller", instance="controller:9108"}'
        values: '1x5 0x30'
      - series: 'oilpipe_controller_historian_rows_total{job="oilpipe-controller", instance="controller:9108"}'
        values: '0+5x5 30x30'
      - series: 'oilpipe_controller_cycles_total{job="oilpipe-controller", instance="controller:9108"}'
        values: '0+5x35'
    alert_rule_test:
      - eval_time: 120s  # failing for 60 s: pending
        alertname: OilpipeHistorianStalled
        exp_alerts: []
      - eval_time: 200s  # failing for 140 s: firing
        alertname: OilpipeHistorianStalled
        exp_alerts:
          - exp_labels:
              severity: warning
              job: oilpipe-controller
              instance: controller:9108
            exp_annotations:
              summary: "Historian stalled on controller:9108"
              description: &historian_description "The controller's historian has not written every cycle for more than 2 minutes: it reports a backlog or write errors (oilpipe_controller_historian_ok = 0; rows wait in memory, the oldest are dropped as gap events when the backlog is full) or it committed no row while cycles ran. Control goes on; check the data volume (disk full, read-only)."

  # The historian says it is fine but commits nothing from 100 s on while cycles go on (a stuck writer).
  - interval: 10s
    input_series:
      - series: 'oilpipe_controller_historian_ok{job="oilpipe-controller", instance="controller:9108"}'
        values: '1x70'
      - series: 'oilpipe_controller_historian_rows_total{job="oilpipe-controller", instance="controller:9108"}'
        values: '0+5x10 50x60'
      - series: 'oilpipe_controller_cycles_total{job="oilpipe-controller", instance="controller:9108"}'
        values: '0+5x70'
    alert_rule_test:
      - eval_time: 350s  # rows moved within the last 5 min
        alertname: OilpipeHistorianStalled
        exp_alerts: []
      - eval_time: 450s  # no row for 5 min since 400 s: pending
        alertname: OilpipeHistorianStalled
        exp_alerts: []
      - eval_time: 560s  # firing
        alertname: OilpipeHistorianStalled
        exp_alerts:
          - exp_labels:
              severity: warning
              job: oilpipe-controller
              instance: controller:9108
            exp_annotations:
              summary: "Historian stalled on controller:9108"
              description: *historian_description

  # A healthy historian, and a service run without one ([historian] enabled = false): no alert.
  - interval: 10s
    input_series:
      - series: 'oilpipe_controller_historian_ok{job="oilpipe-controller", instance="a:9108"}'
        values: '1x70'
      - series: 'oilpipe_controller_historian_rows_total{job="oilpipe-controller", instance="a:9108"}'
        values: '0+5x70'
      - series: 'oilpipe_controller_cycles_total{job="oilpipe-controller", instance="a:9108"}'
        values: '0+5x70'
      - series: 'oilpipe_controller_historian_ok{job="oilpipe-controller", instance="b:9108"}'
        values: '1x70'
      - series: 'oilpipe_controller_historian_rows_total{job="oilpipe-controller", instance="b:9108"}'
        values: '0x70'
      - series: 'oilpipe_controller_cycles_total{job="oilpipe-controller", instance="b:9108"}'
        values: '0+5x70'
    alert_rule_test:
      - eval_time: 400s
        alertname: OilpipeHistorianStalled
        exp_alerts: []
      - eval_time: 650s
        alertname: OilpipeHistorianStalled
        exp_alerts: []

  # ------------------------------------------------------------------ OilpipeSetpointUnreachable
  # The operator asks for more than the line can carry at 40 s; another dispatch alarm is active too.
  - interval: 10s
    input_series:
      - series: 'oilpipe_dispatch_alarm_active{job="oilpipe-controller", instance="controller:9108", alarm="SetpointUnreachable"}'
        values: '0x3 1x20'
      - series: 'oilpipe_dispatch_alarm_active{job="oilpipe-controller", instance="controller:9108", alarm="FlowOutOfBand"}'
        values: '1x23'
    alert_rule_test:
      - eval_time: 30s
        alertname: OilpipeSetpointUnreachable
        exp_alerts: []
      - eval_time: 80s   # unreachable for 40 s: pending
        alertname: OilpipeSetpointUnreachable
        exp_alerts: []
      - eval_time: 120s  # unreachable for 80 s: firing
        alertname: OilpipeSetpointUnreachable
        exp_alerts:
          - exp_labels:
              severity: warning
              job: oilpipe-controller
              instance: controller:9108
              alarm: SetpointUnreachable
            exp_annotations:
              summary: "Flow setpoint unreachable on controller:9108"
              description: "For more than 1 minute the controller in command has reported that the operator's flow setpoint cannot be held within the line's limits (pressures, speeds, line-up). It holds the nearest feasible flow; lower the setpoint or change the line-up."

  # Unreachable for 30 s, then a reachable setpoint: no alert.
  - interval: 10s
    input_series:
      - series: 'oilpipe_dispatch_alarm_active{job="oilpipe-controller", instance="controller:9108", alarm="SetpointUnreachable"}'
        values: '0x3 1x2 0x20'
    alert_rule_test:
      - eval_time: 60s
        alertname: OilpipeSetpointUnreachable
        exp_alerts: []
      - eval_time: 200s
        alertname: OilpipeSetpointUnreachable
        exp_alerts: []
