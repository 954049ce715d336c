// The few Arduino calls the espin sketch uses, for compiling it on the host (tests/test_hw_firmware.py):
// the USB and bus serial ports are byte queues, millis() is a counter the test moves, and pin
// writes are recorded. This checks the sketch's packet handling, not the board.
#pragma once
#include <cstdint>
#include <cstring>
#include <deque>
#include <vector>

#define HIGH 1
#define LOW 0
#define OUTPUT 1

extern unsigned long g_millis;
extern int g_pins[64];
extern int g_modes[64];
inline unsigned long millis() { return g_millis; }
inline void pinMode(int p, int m) { g_modes[p] = m; }
inline void digitalWrite(int p, int v) { g_pins[p] = v; }

struct FakeSerial {
  std::deque<uint8_t> in;
  std::vector<uint8_t> out;
  void begin(unsigned long) {}
  int available() { return (int)in.size(); }
  int read() { int c = in.front(); in.pop_front(); return c; }
  void write(const uint8_t *d, int n) { out.insert(out.end(), d, d + n); }
  void flush() {}
};
extern FakeSerial Serial, Serial1, Serial3;
