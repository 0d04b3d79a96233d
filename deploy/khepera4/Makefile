# The Khepera IV robot program.
#   make sim POLICY=DIR            the program against a `khepera-lab bridge` world (this machine's cc)
#   make robot POLICY=DIR          the program for the robot, with K-Team's cross toolchain and libkhepera
# DIR holds policy.h and policy.c from `khepera-lab export POLICY --format c --out DIR`.
POLICY ?= policy_c
BUILD ?= build
CC ?= cc
CFLAGS ?= -std=c99 -O2 -Wall -Wextra -Werror
SOURCES := main.c control.c radio.c $(POLICY)/policy.c
HEADERS := control.h radio.h robot_io.h $(POLICY)/policy.h

# K-Team's toolchain (Khepera IV user manual, "Programming"): source its env.sh first, which sets
# INCPATH and LIBPATH; the compiler is arm-angstrom-linux-gnueabi-gcc.
CROSS_COMPILE ?= arm-angstrom-linux-gnueabi-
INCPATH ?= /usr/local/khepera4-yocto/build/tmp/sysroots/khepera4/usr/include
LIBPATH ?= /usr/local/khepera4-yocto/build/tmp/sysroots/khepera4/usr/lib

.PHONY: sim robot clean

sim: $(BUILD)/khepera4-sim

robot: $(BUILD)/khepera4

$(BUILD)/khepera4-sim: $(SOURCES) robot_io_sim.c $(HEADERS)
	mkdir -p $(BUILD)
	$(CC) $(CFLAGS) -I. -I$(POLICY) -o $@ $(SOURCES) robot_io_sim.c -lm

$(BUILD)/khepera4: $(SOURCES) robot_io_khepera.c $(HEADERS)
	mkdir -p $(BUILD)
	$(CROSS_COMPILE)gcc $(CFLAGS) -I. -I$(POLICY) -I$(INCPATH) -o $@ $(SOURCES) robot_io_khepera.c -L$(LIBPATH) -lkhepera -lm

clean:
	rm -rf $(BUILD)
