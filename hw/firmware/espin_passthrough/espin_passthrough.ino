// espin pass-through for the OpenCM 9.04 (+ OpenCM 485 EXP): Dynamixel packets from USB go to the
// servo bus (the two section MX-28s, IDs 1 and 2, and the insertion stage's MX-28, ID 3, all on one
// daisy chain) and the servos' answers go back to USB, unchanged, at 1 Mbps. No banner: the host
// (espin, hw/bus/bus.py) speaks Dynamixel Protocol 1.0 or 2.0 itself.
//
// One addition: the board answers as a small Dynamixel device of its own, ID ESPIN_BOARD_ID (200),
// under either protocol, with a control table that drives one digital output: the high-voltage
// supply's enable input (through an opto-coupler or a relay; never the 10 kV itself). espin writes
// the pin and switches it at the plan's jet phases (rig.toml [hv] mode = "output"). The same table
// is emulated by hw/emulator/emulated_board.py and documented in hw/rig/hv.py:
//
//   0 model number (2 bytes, R) = 9040   2 firmware (R)   3 ID (R)
//   10 hv_pin (RW, 255 = none, else D2..D13)   11 hv_on (RW, 0/1)
//   12 watchdog in 10 ms units (RW, 0 = off; default 50 = 500 ms)   13 hv_state (R)
//
// Watchdog: when no byte has come from the host for the watchdog time, the output goes LOW and
// hv_on is cleared, so a crashed or unplugged computer cannot leave the high voltage on.
// Packets for the board are answered here and not sent to the servos; everything else is.
//
// Why not the legacy "DxlTosser" example: it prints "... Orders receiver started" 3 s after boot,
// which reaches the host as garbage in the middle of a status packet.
//
// Select the bus: 485 EXP board (MX-28R/AR, 4-pin RS-485) or the OpenCM's own 3-pin TTL port
// (MX-28T/AT). Build and wiring: README.md beside this folder.

#define ESPIN_BUS_485_EXP 1   // 1: OpenCM 485 EXP (Serial3, direction pin 22); 0: OpenCM TTL (Serial1, pin 28)
#define ESPIN_BOARD_ID 200    // must equal hv.board_id in rig.toml

#if ESPIN_BUS_485_EXP
#define DXL_SERIAL Serial3
#define DXL_DIR_PIN 22
#else
#define DXL_SERIAL Serial1
#define DXL_DIR_PIN 28
#endif

static const unsigned long DXL_BAUD = 1000000UL;  // must equal bus.baud in rig.toml and the servos' baud
static const int LED = 14;                        // OpenCM 9.04 user LED (BOARD_LED_PIN)
static const uint16_t BOARD_MODEL = 9040;
static const uint8_t BOARD_FIRMWARE = 1;
enum { ADDR_HV_PIN = 10, ADDR_HV_ON = 11, ADDR_WATCHDOG = 12, ADDR_HV_STATE = 13, TABLE_SIZE = 14 };

static uint8_t table_[TABLE_SIZE];
static uint8_t host[300];          // bytes from USB not yet handled
static int hostLen = 0;
static uint8_t buf[256];
static unsigned long lastHostMs = 0;

// ---- the high-voltage output ------------------------------------------------------------------
static bool pinAllowed(uint8_t p) { return p >= 2 && p <= 13; }

static void driveHv() {
  uint8_t pin = table_[ADDR_HV_PIN];
  bool on = table_[ADDR_HV_ON] && pinAllowed(pin);
  if (pinAllowed(pin)) digitalWrite(pin, on ? HIGH : LOW);
  table_[ADDR_HV_STATE] = on ? 1 : 0;
}

static void watchdog() {
  uint8_t wd = table_[ADDR_WATCHDOG];
  if (wd && table_[ADDR_HV_ON] && millis() - lastHostMs > 10UL * wd) {
    table_[ADDR_HV_ON] = 0;  // the host must ask again
    driveHv();
  }
}

// ---- checksums ------------------------------------------------------------------------------------
static uint16_t crc16(const uint8_t *d, int n) {  // CRC-16/BUYPASS, as Protocol 2.0
  uint16_t crc = 0;
  for (int i = 0; i < n; i++) {
    crc ^= (uint16_t)d[i] << 8;
    for (int b = 0; b < 8; b++) crc = (crc & 0x8000) ? (crc << 1) ^ 0x8005 : crc << 1;
  }
  return crc;
}

static void sendStatus(bool p2, uint8_t err, const uint8_t *params, int n) {
  // the board's parameters never hold FF FF FD, so P2 byte stuffing is not needed
  int k = 0;
  if (!p2) {
    buf[k++] = 0xFF; buf[k++] = 0xFF; buf[k++] = ESPIN_BOARD_ID; buf[k++] = n + 2; buf[k++] = err;
    uint8_t sum = ESPIN_BOARD_ID + n + 2 + err;
    for (int i = 0; i < n; i++) { buf[k++] = params[i]; sum += params[i]; }
    buf[k++] = ~sum;
  } else {
    int len = n + 4;  // INST + ERR + params + CRC
    buf[k++] = 0xFF; buf[k++] = 0xFF; buf[k++] = 0xFD; buf[k++] = 0x00; buf[k++] = ESPIN_BOARD_ID;
    buf[k++] = len & 0xFF; buf[k++] = len >> 8; buf[k++] = 0x55; buf[k++] = err;
    for (int i = 0; i < n; i++) buf[k++] = params[i];
    uint16_t crc = crc16(buf, k);
    buf[k++] = crc & 0xFF; buf[k++] = crc >> 8;
  }
  Serial.write(buf, k);
}

// ---- the board's own packets -------------------------------------------------------------------------
static uint8_t writeTable(bool p2, int addr, const uint8_t *d, int n) {
  for (int i = 0; i < n; i++) {
    int a = addr + i;
    if (a != ADDR_HV_PIN && a != ADDR_HV_ON && a != ADDR_WATCHDOG) return p2 ? 0x07 : 0x08;  // access / range
    if ((a == ADDR_HV_PIN && d[i] != 255 && !pinAllowed(d[i])) || (a == ADDR_HV_ON && d[i] > 1)) return p2 ? 0x06 : 0x08;
  }
  for (int i = 0; i < n; i++) {
    int a = addr + i;
    if (a == ADDR_HV_PIN) {
      uint8_t old = table_[ADDR_HV_PIN];
      if (pinAllowed(old)) digitalWrite(old, LOW);
      if (pinAllowed(d[i])) { pinMode(d[i], OUTPUT); digitalWrite(d[i], LOW); }
    }
    table_[a] = d[i];
  }
  driveHv();
  return 0;
}

static void handleBoard(bool p2, uint8_t inst, const uint8_t *prm, int n) {
  if (inst == 0x01) {  // PING: P2 answers with the model number and firmware
    uint8_t m[3] = {BOARD_MODEL & 0xFF, BOARD_MODEL >> 8, BOARD_FIRMWARE};
    sendStatus(p2, 0, m, p2 ? 3 : 0);
  } else if (inst == 0x02) {  // READ addr, len
    int addr = p2 ? prm[0] | (prm[1] << 8) : prm[0];
    int len = p2 ? prm[2] | (prm[3] << 8) : prm[1];
    if (n < (p2 ? 4 : 2) || len <= 0 || addr + len > TABLE_SIZE) { sendStatus(p2, p2 ? 0x04 : 0x08, 0, 0); return; }
    sendStatus(p2, 0, table_ + addr, len);
  } else if (inst == 0x03) {  // WRITE addr, data...
    int hdr = p2 ? 2 : 1;
    if (n <= hdr) { sendStatus(p2, p2 ? 0x05 : 0x40, 0, 0); return; }
    int addr = p2 ? prm[0] | (prm[1] << 8) : prm[0];
    sendStatus(p2, writeTable(p2, addr, prm + hdr, n - hdr), 0, 0);
  } else {
    sendStatus(p2, p2 ? 0x02 : 0x40, 0, 0);  // instruction error
  }
}

// One whole packet at the start of host[]: its length, or 0 if incomplete; -1 if host[0] is not a header.
static int packetLength(bool *p2) {
  if (hostLen < 1) return 0;
  if (host[0] != 0xFF) return -1;
  if (hostLen < 4) return 0;
  if (host[1] != 0xFF) return -1;
  *p2 = host[2] == 0xFD && host[3] == 0x00;
  if (!*p2) return 4 + host[3] <= hostLen ? 4 + host[3] : 0;
  if (hostLen < 7) return 0;
  int total = 7 + (host[5] | (host[6] << 8));
  if (total > (int)sizeof(host)) return -1;
  return total <= hostLen ? total : 0;
}

static void toBus(const uint8_t *d, int n) {
  digitalWrite(LED, LOW);
  digitalWrite(DXL_DIR_PIN, HIGH);  // drive the half-duplex bus
  DXL_SERIAL.write(d, n);
  DXL_SERIAL.flush();               // wait until the last stop bit has left the UART
  digitalWrite(DXL_DIR_PIN, LOW);   // release the bus before the servo answers (return delay)
  digitalWrite(LED, HIGH);
}

static void handleHost() {
  while (hostLen > 0) {
    bool p2 = false;
    int total = packetLength(&p2);
    if (total == 0) return;  // wait for the rest
    if (total < 0) total = 1;  // not a header: pass the byte on as it came
    bool mine = total > 4 && host[p2 ? 4 : 2] == ESPIN_BOARD_ID;
    if (mine && p2 && crc16(host, total - 2) != (host[total - 2] | (host[total - 1] << 8))) mine = false;
    if (mine && !p2) {
      uint8_t sum = 0;
      for (int i = 2; i < total - 1; i++) sum += host[i];
      if ((uint8_t)~sum != host[total - 1]) mine = false;
    }
    if (mine) {
      int p = p2 ? 8 : 5;  // first parameter byte
      handleBoard(p2, host[p - 1], host + p, total - p - (p2 ? 2 : 1));
    } else {
      toBus(host, total);
    }
    memmove(host, host + total, hostLen - total);
    hostLen -= total;
  }
}

void setup() {
  pinMode(LED, OUTPUT);
  digitalWrite(LED, HIGH);
  pinMode(DXL_DIR_PIN, OUTPUT);
  digitalWrite(DXL_DIR_PIN, LOW);  // listen
  DXL_SERIAL.begin(DXL_BAUD);
  Serial.begin(DXL_BAUD);          // USB CDC: the rate is ignored, USB full speed is used
  table_[0] = BOARD_MODEL & 0xFF; table_[1] = BOARD_MODEL >> 8; table_[2] = BOARD_FIRMWARE;
  table_[3] = ESPIN_BOARD_ID; table_[ADDR_HV_PIN] = 255; table_[ADDR_WATCHDOG] = 50;
  // deliberately silent: anything printed here would corrupt the first status packet
}

void loop() {
  // host -> the board or the servos
  int n = Serial.available();
  while (n-- > 0 && hostLen < (int)sizeof(host)) {
    host[hostLen++] = (uint8_t)Serial.read();
    lastHostMs = millis();
  }
  handleHost();
  watchdog();
  // servos -> host
  n = DXL_SERIAL.available();
  if (n > 0) {
    if (n > (int)sizeof(buf)) n = sizeof(buf);
    for (int i = 0; i < n; i++) buf[i] = (uint8_t)DXL_SERIAL.read();
    Serial.write(buf, n);
  }
}
