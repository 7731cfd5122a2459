# The exporter's side, on the machine the board and its turntable hang on:
# `labgrid-exporter -c COORDINATOR:20408 exporter.yaml` (ser2net must be installed there).
# Then once, anywhere: labgrid-client -p compass create; labgrid-client -p compass add-match 'EXPORTER/compass-1/*'
compass-1:
  board:
    cls: USBSerialPort
    match:
      ID_SERIAL_SHORT: "SIM-00000001"   # the board's USB serial number (udevadm info /dev/ttyUSB0)
    speed: 115200
  turntable:
    cls: USBSerialPort
    match:
      ID_VENDOR_ID: "2341"              # an Arduino running GRBL
    speed: 115200
