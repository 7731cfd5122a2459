# A compass board in a labgrid place: `compass-bench --lg-env environment.yaml info`, the station with
# `compass-bench --lg-env environment.yaml calibrate --stage labgrid`, the board suite with
# `pytest -p labgrid --lg-env environment.yaml tests/board` (docs/integrations.md, "labgrid").
# The place (LG_PLACE, default compass) must be acquired first: `labgrid-client -p compass acquire`.
# The coordinator is LG_COORDINATOR (default 127.0.0.1:20408), or options: coordinator_address below.
targets:
  main:
    resources:
      RemotePlace:
        name: !template "$LG_PLACE"
    drivers:
      # power: the board's supply through any labgrid power driver (before CompassBoardDriver, which binds it);
      # compass-bench calibrate --power labgrid then power-cycles a board that stopped answering
      # ExternalPowerDriver:
      #   cmd_on: "switch-tool on 3"
      #   cmd_off: "switch-tool off 3"
      # (power end)
      CompassBoardDriver:
        bindings:
          port: board          # the exporter's resource name (exporter.yaml)
      CompassTurntableDriver:
        bindings:
          port: turntable
imports:
  - bench.integrations.labgrid_driver
