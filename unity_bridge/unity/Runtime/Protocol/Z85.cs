using System;
using System.Text;

namespace Comanip.Headset.Protocol
{
    /// <summary>
    /// ZeroMQ's Z85 text encoding of binary keys (RFC 32). CURVE keys are configured as the
    /// 40-character Z85 strings pyzmq prints; NetMQ's byte[] key API exists in every 4.x release,
    /// its Z85 string overloads only in later ones, so the decoding lives here.
    /// </summary>
    public static class Z85
    {
        private const string Alphabet = "0123456789abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ.-:+=^!/*?&<>()[]{}@%$#";

        public static byte[] Decode(string text)
        {
            if (text == null || text.Length % 5 != 0)
                throw new FormatException("Z85 text length must be a multiple of 5");
            var output = new byte[text.Length / 5 * 4];
            for (int block = 0; block < text.Length / 5; block++)
            {
                ulong value = 0;
                for (int i = 0; i < 5; i++)
                {
                    int digit = Alphabet.IndexOf(text[block * 5 + i]);
                    if (digit < 0)
                        throw new FormatException("invalid Z85 character '" + text[block * 5 + i] + "' at " + (block * 5 + i));
                    value = value * 85 + (ulong)digit;
                }
                if (value > uint.MaxValue)
                    throw new FormatException("invalid Z85 block at " + block * 5);
                for (int i = 0; i < 4; i++)
                    output[block * 4 + i] = (byte)(value >> (24 - 8 * i));
            }
            return output;
        }

        public static string Encode(byte[] data)
        {
            if (data.Length % 4 != 0)
                throw new ArgumentException("Z85 input length must be a multiple of 4");
            var sb = new StringBuilder(data.Length / 4 * 5);
            for (int block = 0; block < data.Length / 4; block++)
            {
                uint value = ((uint)data[block * 4] << 24) | ((uint)data[block * 4 + 1] << 16)
                             | ((uint)data[block * 4 + 2] << 8) | data[block * 4 + 3];
                var chars = new char[5];
                for (int i = 4; i >= 0; i--)
                {
                    chars[i] = Alphabet[(int)(value % 85)];
                    value /= 85;
                }
                sb.Append(chars);
            }
            return sb.ToString();
        }

        /// <summary>A 32-byte CURVE key from its Z85 form, with an error naming <paramref name="what"/>.</summary>
        public static byte[] DecodeCurveKey(string text, string what)
        {
            if (text == null || text.Trim().Length != 40)
                throw new FormatException(what + " must be a 40-character Z85 CURVE key");
            return Decode(text.Trim());
        }
    }
}
