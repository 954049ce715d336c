// Host harness for hw/firmware/espin_passthrough: reads commands on stdin, one per line,
//   H <hex>   bytes from the host (USB) to the board      B <hex>   bytes from the servo bus
//   T <ms>    time passes
// runs loop() until nothing changes, and prints what came out:
//   U <hex>   to USB        S <hex>   to the servo bus        P <pin> <state> for pins 2..13 set HIGH
#include <cstdio>
#include <string>
#include "Arduino.h"

unsigned long g_millis = 0;
int g_pins[64];
int g_modes[64];
FakeSerial Serial, Serial1, Serial3;

#include "../../hw/firmware/espin_passthrough/espin_passthrough.ino"

static void hexTo(const char *s, std::deque<uint8_t> &q) {
  unsigned v;
  while (sscanf(s, "%2x", &v) == 1) { q.push_back((uint8_t)v); s += 2; while (*s == ' ') s++; }
}

static void dump(char tag, std::vector<uint8_t> &v) {
  printf("%c ", tag);
  for (uint8_t b : v) printf("%02x", b);
  printf("\n");
  v.clear();
}

int main() {
  setup();
  char line[8192];
  while (fgets(line, sizeof line, stdin)) {
    if (line[0] == 'H') hexTo(line + 2, Serial.in);
    else if (line[0] == 'B') hexTo(line + 2, DXL_SERIAL.in);
    else if (line[0] == 'T') g_millis += strtoul(line + 2, nullptr, 10);
    for (int i = 0; i < 8; i++) loop();
    dump('U', Serial.out);
    dump('S', DXL_SERIAL.out);
    printf("P");
    for (int p = 2; p <= 13; p++) if (g_pins[p]) printf(" %d", p);
    printf("\n");
    fflush(stdout);
  }
  return 0;
}
