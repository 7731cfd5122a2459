/* CRC-16/CCITT-FALSE (every serial frame) and CRC-8/SMBUS (the I2C PEC). */
#include "kmz_protocol.h"

uint16_t kmz_crc16(const uint8_t *data, size_t length, uint16_t crc)
{
    size_t i;
    int bit;
    for (i = 0; i < length; i++) {
        crc = (uint16_t)(crc ^ (uint16_t)((unsigned)data[i] << 8)); /* unsigned: a 16-bit int would overflow */
        for (bit = 0; bit < 8; bit++) {
            crc = (crc & 0x8000u) ? (uint16_t)(((unsigned)crc << 1) ^ 0x1021u) : (uint16_t)((unsigned)crc << 1);
        }
    }
    return crc;
}

uint8_t kmz_crc8_smbus(const uint8_t *data, size_t length, uint8_t crc)
{
    size_t i;
    int bit;
    for (i = 0; i < length; i++) {
        crc ^= data[i];
        for (bit = 0; bit < 8; bit++) {
            crc = (crc & 0x80u) ? (uint8_t)(((unsigned)crc << 1) ^ 0x07u) : (uint8_t)((unsigned)crc << 1);
        }
    }
    return crc;
}
