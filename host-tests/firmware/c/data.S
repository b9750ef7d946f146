/* The model blob, the point cloud pair and the golden result, in flash (64-byte aligned: the
 * engine views tensors in place). Assembled with -I pointing at host-tests/firmware/data. */
    .section .rodata.firmware_data, "a"
    .balign 64
    .global micro_blob, micro_blob_end
micro_blob:
    .incbin "micro.speal"
micro_blob_end:
    .balign 64
    .global ref_points, ref_points_end
ref_points:
    .incbin "ref.f32"
ref_points_end:
    .balign 64
    .global src_points, src_points_end
src_points:
    .incbin "src.f32"
src_points_end:
    .balign 64
    .global expected_bits
expected_bits:
    .incbin "expected.bin"
    .section .note.GNU-stack, "", %progbits
