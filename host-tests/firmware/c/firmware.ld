/* The C firmware's image: vectors, code and constants (the blob and the pair) in FLASH,
   data, bss and the stack in RAM, the registration arena in PSRAM. No heap section. */
INCLUDE memory.ld

ENTRY(reset_handler)

SECTIONS
{
  .vectors : { KEEP(*(.vectors)) } > FLASH
  .text : { *(.text .text.*) } > FLASH
  .rodata : ALIGN(64) { *(.rodata .rodata.*) } > FLASH
  .ARM.exidx : { *(.ARM.exidx .ARM.exidx.* .gnu.linkonce.armexidx.*) } > FLASH

  .data : ALIGN(8)
  {
    _sdata = .;
    *(.data .data.*)
    . = ALIGN(8);
    _edata = .;
  } > RAM AT > FLASH
  _sidata = LOADADDR(.data);

  .bss (NOLOAD) : ALIGN(8)
  {
    _sbss = .;
    *(.bss .bss.* COMMON)
    . = ALIGN(8);
    _ebss = .;
  } > RAM

  .arena (NOLOAD) : ALIGN(64) { *(.arena .arena.*) } > PSRAM

  _stack_top = ORIGIN(RAM) + LENGTH(RAM);
}
