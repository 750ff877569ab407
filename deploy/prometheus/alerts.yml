# Alert rules of the oilpipe controller service (docs/observability.md explains each one).
# Only metrics of the service's own /metrics page (controller/service/telemetry.py); checked by
#   promtool check rules deploy/prometheus/alerts.yml
#   promtool test rules deploy/prometheus/alerts.test.yml
# (tests/test_observability_rules.py runs both and checks every metric name against a real service).
# Loaded by deploy/prometheus.yml (rule_files); evaluated every 10 s (its evaluation_interval).
groups:
  - name: oilpipe-controller
    rules:
      - alert: OilpipeStationLocalMode
        # A station's PLC reports local mode: its heartbeat watchdog tripped (no heartbeat from the
        # controller for max(3 cycles, [plc] watchdog_min_s)) or it was released to local by hand.
        expr: max by (job, instance, station) (oilpipe_station_state{state="local_mode"}) == 1
        for: 30s
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.station }} in local mode on {{ $labels.instance }}"
          description: >-
            The station PLC of {{ $labels.station }} reports local mode for more than 30 s: its
            heartbeat watchdog tripped (the controller's heartbeat stopped for longer than
            max(3 cycles, watchdog_min_s)) or the station was released to local on site. The
            controller does not command this station until it takes it back. Check the controller's
            liveness (/healthz), the plant link and the station's event log.

      - alert: OilpipeFallbackActive
        # The mode machine is in Fallback (PID or hold) for longer than a link glitch's 30 cycles.
        expr: max by (job, instance, kind) (oilpipe_controller_fallback_active) == 1
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "Controller in Fallback ({{ $labels.kind }}) on {{ $labels.instance }}"
          description: >-
            The controller has been in the Fallback mode (kind {{ $labels.kind }}: pid = the PID
            baseline controls, hold = the commands are held) for more than 2 minutes, longer than
            the 30 healthy cycles after a plant-link loss. The adaptive MPC is not in command; see
            the fallback reason in the historian's mode_change events or the dispatch server's
            FallbackActive alarm.

      - alert: OilpipeCycleOverruns
        # More than 2 cycles in 5 minutes started more than 10 % of the period after their deadline.
        expr: increase(oilpipe_controller_overruns_total[5m]) > 2
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "Control cycles overrunning on {{ $labels.instance }}"
          description: >-
            {{ $value | printf "%.0f" }} control cycles in the last 5 minutes started more than
            10 % of the period after their deadline. The host is overloaded or a stage is slow
            (oilpipe_controller_stage_duration_seconds, oilpipe_controller_stage_over_budget_total);
            a long stall lets the stations' watchdog take them to local mode.

      - alert: OilpipePlantLinkDown
        # The plant (the stations' PLCs) does not answer the controller.
        expr: oilpipe_controller_link_up == 0
        for: 30s
        labels:
          severity: critical
        annotations:
          summary: "Plant link down on {{ $labels.instance }}"
          description: >-
            The controller has had no answer from the plant for more than 30 s. It writes nothing
            and the stations' own watchdog holds them in local mode; on return it goes through
            Fallback for 30 cycles. Failed requests by category:
            oilpipe_controller_link_failures_total.

      - alert: OilpipeHistorianStalled
        # The historian cannot write (backlog or errors), or committed no row for 5 minutes of cycles.
        expr: >-
          oilpipe_controller_historian_ok == 0
          or (increase(oilpipe_controller_historian_rows_total[5m]) == 0
              and increase(oilpipe_controller_cycles_total[5m]) > 0
              and oilpipe_controller_historian_rows_total > 0)
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "Historian stalled on {{ $labels.instance }}"
          description: >-
            The controller's historian has not written every cycle for more than 2 minutes: it
            reports a backlog or write errors (oilpipe_controller_historian_ok = 0; rows wait in
            memory, the oldest are dropped as gap events when the backlog is full) or it committed
            no row while cycles ran. Control goes on; check the data volume (disk full, read-only).

      - alert: OilpipeSetpointUnreachable
        # The controller in command reports the setpoint out of reach within the limits
        # (the dispatch alarm SetpointUnreachable; needs [dispatch] enabled, as deploy/config has it).
        expr: oilpipe_dispatch_alarm_active{alarm="SetpointUnreachable"} == 1
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "Flow setpoint unreachable on {{ $labels.instance }}"
          description: >-
            For more than 1 minute the controller in command has reported that the operator's flow
            setpoint cannot be held within the line's limits (pressures, speeds, line-up). It
            holds the nearest feasible flow; lower the setpoint or change the line-up.
