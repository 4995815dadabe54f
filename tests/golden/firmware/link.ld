/* golden banner */
/* QEMU mps2-an386: ZBT SSRAM1 at 0x00000000 holds code and constants (the "flash"),
 * ZBT SSRAM2/3 at 0x20000000 the data, the bss and a 65536-byte stack. */
MEMORY
{
  FLASH (rx) : ORIGIN = 0x00000000, LENGTH = 4M
  RAM (rwx)  : ORIGIN = 0x20000000, LENGTH = 4M
}
ENTRY(pil_reset)
SECTIONS
{
  .text : { KEEP(*(.vectors)) *(.text .text.*) . = ALIGN(4); } > FLASH
  .rodata : { *(.rodata .rodata.*) . = ALIGN(4); } > FLASH
  .ARM.exidx : { *(.ARM.exidx* .gnu.linkonce.armexidx.*) } > FLASH
  .data : { __data_start = .; *(.data .data.*) . = ALIGN(4); __data_end = .; } > RAM AT > FLASH
  __data_load = LOADADDR(.data);
  .bss (NOLOAD) : { __bss_start = .; *(.bss .bss.* COMMON) . = ALIGN(4); __bss_end = .; } > RAM
  .stack (NOLOAD) : { . = ALIGN(8); __stack_limit = .; . += 65536; __stack_top = .; } > RAM
}
