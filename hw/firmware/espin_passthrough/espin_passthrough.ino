// espin pass-through for the OpenCM 9.04 (+ OpenCM 485 EXP): bytes from USB go to the Dynamixel
// bus and bytes from the bus go back to USB, unchanged, at 1 Mbps. No banner, no parsing: the
// host (espin, hw/bus.py) speaks Dynamixel Protocol 1.0 or 2.0 itself.
//
// Why not the legacy "DxlTosser" example: it prints "... Orders receiver started" 3 s after boot,
// which reaches the host as garbage in the middle of a status packet.
//
// Select the bus: 485 EXP board (MX-28R/AR, 4-pin RS-485) or the OpenCM's own 3-pin TTL port
// (MX-28T/AT). Build and wiring: README.md beside this folder.

#define ESPIN_BUS_485_EXP 1   // 1: OpenCM 485 EXP (Serial3, direction pin 22); 0: OpenCM TTL (Serial1, pin 28)

#if ESPIN_BUS_485_EXP
#define DXL_SERIAL Serial3
#define DXL_DIR_PIN 22
#else
#define DXL_SERIAL Serial1
#define DXL_DIR_PIN 28
#endif

static const unsigned long DXL_BAUD = 1000000UL;  // must equal bus.baud in rig.toml and the servos' baud
static const int LED = 14;                        // OpenCM 9.04 user LED (BOARD_LED_PIN)
static uint8_t buf[256];

void setup() {
  pinMode(LED, OUTPUT);
  digitalWrite(LED, HIGH);
  pinMode(DXL_DIR_PIN, OUTPUT);
  digitalWrite(DXL_DIR_PIN, LOW);  // listen
  DXL_SERIAL.begin(DXL_BAUD);
  Serial.begin(DXL_BAUD);          // USB CDC: the rate is ignored, USB full speed is used
  // deliberately silent: anything printed here would corrupt the first status packet
}

void loop() {
  // host -> servos
  int n = Serial.available();
  if (n > 0) {
    if (n > (int)sizeof(buf)) n = sizeof(buf);
    for (int i = 0; i < n; i++) buf[i] = (uint8_t)Serial.read();
    digitalWrite(LED, LOW);
    digitalWrite(DXL_DIR_PIN, HIGH);  // drive the half-duplex bus
    DXL_SERIAL.write(buf, n);
    DXL_SERIAL.flush();               // wait until the last stop bit has left the UART
    digitalWrite(DXL_DIR_PIN, LOW);   // release the bus before the servo answers (return delay)
    digitalWrite(LED, HIGH);
  }
  // servos -> host
  n = DXL_SERIAL.available();
  if (n > 0) {
    if (n > (int)sizeof(buf)) n = sizeof(buf);
    for (int i = 0; i < n; i++) buf[i] = (uint8_t)DXL_SERIAL.read();
    Serial.write(buf, n);
  }
}
