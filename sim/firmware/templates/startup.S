/* Bare-metal start-up of the processor-in-the-loop program for QEMU's mps2-an386 board
 * (Cortex-M4 with FPU): vector table, FPU enable, .data/.bss set-up, semihosting, and the
 * measured call (stack painting) and the instruction-count calibration loop. */
    .syntax unified
    .cpu cortex-m4
    .fpu fpv4-sp-d16
    .thumb

    .section .vectors, "a"
    .align 2
    .global pil_vectors
pil_vectors:
    .word __stack_top          /* initial main stack pointer */
    .word pil_reset            /* reset */
    .rept 14
    .word pil_fault            /* NMI, HardFault, MemManage, BusFault, UsageFault, ... */
    .endr

    .text
    .align 2

/* reset: FPU on (CPACR: CP10 and CP11 full access), copy .data, zero .bss, main, exit */
    .global pil_reset
    .type pil_reset, %function
    .thumb_func
pil_reset:
    ldr r0, =0xE000ED88
    ldr r1, [r0]
    orr r1, r1, #(0xF << 20)
    str r1, [r0]
    dsb
    isb
    ldr r0, =__data_load
    ldr r1, =__data_start
    ldr r2, =__data_end
1:  cmp r1, r2
    bhs 2f
    ldr r3, [r0], #4
    str r3, [r1], #4
    b 1b
2:  ldr r1, =__bss_start
    ldr r2, =__bss_end
    movs r3, #0
3:  cmp r1, r2
    bhs 4f
    str r3, [r1], #4
    b 3b
4:  bl main
    bl pil_exit
    b .
    .size pil_reset, . - pil_reset

/* any fault: report it and stop the emulator with a failure status */
    .global pil_fault
    .type pil_fault, %function
    .thumb_func
pil_fault:
    ldr r1, =pil_fault_text
    movs r0, #0x04             /* SYS_WRITE0 */
    bkpt 0xab
    movs r0, #1
    bl pil_exit
    b .
    .size pil_fault, . - pil_fault

/* int pil_semihost(int op, const void *arg): one ARM semihosting call */
    .global pil_semihost
    .type pil_semihost, %function
    .thumb_func
pil_semihost:
    bkpt 0xab
    bx lr
    .size pil_semihost, . - pil_semihost

/* void pil_call(struct pil_call *c): paint the free stack [__stack_limit, sp) with
 * PIL_PAINT, call c->fn(c->arg, c->res, c->iw, c->w, 0), then find the lowest word that is
 * no longer the pattern: c->stack = bytes the call used below the stack pointer it was
 * entered with (the callee's frames; the 5th argument's slot is the caller's).
 * struct pil_call { fn; arg; res; iw; w; int status; unsigned stack; } (7 words). */
    .global pil_call
    .type pil_call, %function
    .thumb_func
pil_call:
    push {r4-r8, lr}
    mov r4, r0
    sub sp, sp, #8             /* outgoing argument area: mem = 0 */
    movs r0, #0
    str r0, [sp]
    mov r5, sp                 /* the callee's entry sp */
    ldr r6, =__stack_limit
    ldr r7, =0xDEADBEEF        /* PIL_PAINT */
    mov r0, r6
5:  cmp r0, r5
    bhs 6f
    str r7, [r0], #4
    b 5b
6:  ldr r0, [r4, #4]
    ldr r1, [r4, #8]
    ldr r2, [r4, #12]
    ldr r3, [r4, #16]
    ldr r12, [r4, #0]
    blx r12
    str r0, [r4, #20]
    mov r0, r6
7:  cmp r0, r5
    bhs 8f
    ldr r1, [r0]
    cmp r1, r7
    bne 8f
    adds r0, r0, #4
    b 7b
8:  subs r0, r5, r0
    str r0, [r4, #24]
    add sp, sp, #8
    pop {r4-r8, pc}
    .size pil_call, . - pil_call

/* void pil_calibrate(unsigned n), n >= 1: exactly 2 n + 1 instructions from its first
 * instruction to its return, the instruction counter's known-length reference */
    .global pil_calibrate
    .type pil_calibrate, %function
    .thumb_func
pil_calibrate:
9:  subs r0, r0, #1
    bne 9b
    bx lr
    .size pil_calibrate, . - pil_calibrate

/* void pil_calibrate_it(unsigned n), n >= 1: 5 n + 1 instructions issued, of which n are
 * skipped by their IT block's condition (one of moveq / movne per pass) */
    .global pil_calibrate_it
    .type pil_calibrate_it, %function
    .thumb_func
pil_calibrate_it:
10: subs r0, r0, #1
    ite eq
    moveq r1, #1
    movne r1, #2
    bne 10b
    bx lr
    .size pil_calibrate_it, . - pil_calibrate_it

    .section .rodata
pil_fault_text:
    .asciz "PIL FAULT\n"
