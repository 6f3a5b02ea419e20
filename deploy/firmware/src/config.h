/* Build-time configuration. Every value can be overridden from make, e.g.
 * `make TICKS_PER_REV=2 ENCODER_QUAD=0 EVERY_TICKS=40` (the paper profile, `make PROFILE=paper`). */
#ifndef CONVOY_CONFIG_H
#define CONVOY_CONFIG_H

#ifndef F_CPU
#define F_CPU 16000000UL
#endif
#ifndef BAUD
#define BAUD 115200UL
#endif

/* Encoder counts per wheel revolution after decoding (quadrature: 4 x the disc's pulses). Must
 * match the host's --robot-profile / --ticks-per-rev. */
#ifndef TICKS_PER_REV
#define TICKS_PER_REV 360
#endif
/* 1: A/B quadrature decoded on every edge of both channels (x4). 0: one channel, rising edges
 * only, the sign taken from the direction the motor is driven (the paper's 2 PPR encoder). */
#ifndef ENCODER_QUAD
#define ENCODER_QUAD 1
#endif

/* E line every E_PERIOD_MS; EVERY_TICKS > 0 adds one whenever either wheel has moved that many
 * counts since the last such report (the paper reports every 40 counts). */
#ifndef E_PERIOD_MS
#define E_PERIOD_MS 20
#endif
#ifndef EVERY_TICKS
#define EVERY_TICKS 0
#endif

/* Compass: 1 QMC5883L (0x0D), 2 HMC5883L (0x1E), 0 none (E lines without heading). */
#ifndef COMPASS
#define COMPASS 1
#endif
/* Added to the computed heading: the sensor's mounting yaw plus the local declination. */
#ifndef HEADING_OFFSET_MDEG
#define HEADING_OFFSET_MDEG 0L
#endif

/* Wheel speed at full duty (mrad/s): the motors' loaded speed at the supply voltage. It is the
 * speed loop's feedforward; the PI removes what it gets wrong. */
#ifndef OMEGA_FULL_MRAD
#define OMEGA_FULL_MRAD 20000L
#endif
/* Commands are scaled (both wheels by one factor, keeping the curvature) to this limit. */
#ifndef MAX_WHEEL_MRAD
#define MAX_WHEEL_MRAD 16667L
#endif
/* Speed loop, run every CONTROL_MS: duty = target / OMEGA_FULL + KP e + KI integral(e). */
#ifndef CONTROL_MS
#define CONTROL_MS 10
#endif
#if ENCODER_QUAD
#ifndef KP
#define KP 0.02f /* duty per rad/s */
#endif
#ifndef KI
#define KI 0.2f /* duty per rad */
#endif
#else
/* Two counts a revolution measure speed far too coarsely for much feedback: mostly feedforward. */
#ifndef KP
#define KP 0.005f
#endif
#ifndef KI
#define KI 0.02f
#endif
#endif

/* Hardware watchdog: the main loop must come round within this (wdt.h constant). */
#ifndef WDT_TIMEOUT
#define WDT_TIMEOUT WDTO_250MS
#endif

/* 1: a "HANG" line hangs the main loop (tests of the hardware watchdog). Never for a robot. */
#ifndef DEBUG_HANG
#define DEBUG_HANG 0
#endif

#define FW_VERSION "1.0"

#endif
